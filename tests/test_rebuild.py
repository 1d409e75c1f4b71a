"""The rebuilt FSM of Section IV-B: frontier, working node, K, expansion, leaves, export."""

from __future__ import annotations

import json

import networkx as nx
import numpy as np
import pytest

from gstlo_cli.learn.rebuild import RebuiltFSM


def test_starts_at_v0_with_compiled_fsm_layout():
    r = RebuiltFSM(3)
    assert r.graph.graph == {"initial": "v0", "accepting": "vT"}
    assert r.frontier == ["v0"] and r.working_node == "v0" and not r.done


def test_k_trajectories_without_discovery_make_the_node_stale():
    r = RebuiltFSM(3)
    r.record_trajectories(2)
    assert r.record_discovery([0])
    r.record_trajectories(2)
    assert not r.stale
    assert not r.record_discovery([0])  # known already: no reset
    r.record_trajectories(1)
    assert r.stale


def test_expansion_leaves_and_paths():
    rng = np.random.default_rng(0)
    r = RebuiltFSM(1)
    (n1, n2) = r.expand([4, 7], rng)
    assert set(r.frontier) == {n1, n2}
    assert r.working_node in (n1, n2)
    assert r.graph.nodes[n1]["state"] == 4
    # Work through the tree: the node with state 4 gets a child with state 7 (a state may
    # sit on several nodes), the others are leaves.
    while not r.done:
        w = r.working_node
        if r.graph.nodes[w]["state"] == 4 and r.depth(w) == 1:
            r.expand([7], rng)
        else:
            r.close_as_leaf(rng)
    assert r.working_node is None
    chains = {tuple(r.path_states(n)) for n in r.graph.predecessors("vT")}
    assert chains == {(4, 7), (7,)}
    with pytest.raises(ValueError, match="no working node"):
        r.close_as_leaf(rng)


def test_v0_cannot_be_a_leaf_and_dead_ends_are_listed():
    rng = np.random.default_rng(0)
    r = RebuiltFSM(1)
    with pytest.raises(ValueError, match="v0 cannot"):
        r.close_as_leaf(rng)
    r2 = RebuiltFSM(1)
    r2.close_dead_end(rng)
    assert r2.dead_ends == ["v0"] and r2.done


def test_random_working_node_is_reproducible():
    picks = []
    for _ in range(2):
        rng = np.random.default_rng(42)
        r = RebuiltFSM(1)
        r.expand([0, 1, 2, 3], rng)
        seq = []
        while not r.done:
            seq.append(r.working_node)
            r.close_as_leaf(rng)
        picks.append(seq)
    assert picks[0] == picks[1] and sorted(picks[0]) == ["n1", "n2", "n3", "n4"]


def test_json_and_dot_export_round_trip():
    rng = np.random.default_rng(0)
    r = RebuiltFSM(5)
    r.record_discovery([2])
    r.expand([2], rng)
    r.record_trajectories(3)
    data = json.loads(r.dumps())
    back = RebuiltFSM.from_json(data)
    assert nx.utils.graphs_equal(back.graph, r.graph)
    assert back.graph.graph == r.graph.graph
    assert (back.frontier, back.working_node, back.since_discovery) == (
        r.frontier,
        r.working_node,
        r.since_discovery,
    )
    dot = r.to_dot()
    assert dot.startswith("digraph") and '"v0" -> "n1"' in dot and "style=dashed" in dot
