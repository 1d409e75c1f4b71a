"""The rebuilt FSM of Section IV-B: frontier, working node, K, expansion, leaves, export."""

from __future__ import annotations

import json

import networkx as nx
import numpy as np
import pytest

from gstlo_cli.learn.rebuild import RebuiltFSM, prefix_shape
from gstlo_cli.tl import compile_fsm, language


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


def _shape(formula: str):
    return prefix_shape(language(compile_fsm(formula), satisfiable_only=True))


def test_prefix_shape_counts_next_symbols_and_endings():
    # (g&e|d&b)&a&c|f: v0 has 7 next symbols; after f the word ends, after g comes e (the
    # operands of & follow one another), after a or c one of 5 (g, e, d, b and the other)
    shape = _shape("(g&e|d&b)&a&c|f")
    assert shape[0] == [(7, False)]
    assert (0, True) in shape[1] and {n for n, _ in shape[1]} == {0, 1, 5}
    assert {n for n, ends in shape[4]} == {0} and all(ends for _, ends in shape[4])
    # renaming the symbols changes nothing
    assert sorted(_shape("a;(b|c)")[1]) == sorted(_shape("x;(y|z)")[1]) == [(2, False)]


def test_a_tree_that_took_one_branch_only_is_incomplete_where_it_branches():
    rng = np.random.default_rng(0)
    shape = _shape("(g&e|d&b)&a&c|f")
    r = RebuiltFSM(1)
    (n1,) = r.expand([0], rng)  # every success took f
    r.close_as_leaf(rng)
    assert r.done
    # v0 has 1 child where the task has 7; the leaf f stands for the ending prefix "f"
    assert r.incomplete_nodes(shape) == ["v0"]
    r.reopen(["v0"], rng)
    assert r.working_node == "v0" and r.reopened == {"v0": [0]} and not r.done
    assert r.children("v0") == [n1]
    # a reopened node that finds nothing more is closed again, keeps its child, is no dead end
    r.close_dead_end(rng)
    assert r.done and r.dead_ends == [] and r.children("v0") == [n1]
    assert r.incomplete_nodes(shape) == []  # reopened once only
    back = RebuiltFSM.from_json(json.loads(r.dumps()))
    assert back.reopened == {"v0": [0]}


def test_complete_trees_and_dead_ends_are_not_reopened():
    rng = np.random.default_rng(0)
    shape = _shape("a;(b|c)")
    r = RebuiltFSM(1)
    (a,) = r.expand([0], rng)
    r.expand([1, 2], rng)
    while not r.done:
        r.close_as_leaf(rng)
    assert r.incomplete_nodes(shape) == []
    # a node with one child where the task has two after a is incomplete; a dead end is not
    r2 = RebuiltFSM(1)
    r2.expand([0], rng)
    r2.expand([1], rng)
    r2.close_dead_end(rng)
    assert r2.done and r2.incomplete_nodes(shape) == ["n1"]
    r3 = RebuiltFSM(1)
    r3.expand([0], rng)
    r3.close_dead_end(rng)
    assert r3.incomplete_nodes(shape) == []


def test_siblings_carry_distinct_important_states():
    rng = np.random.default_rng(0)
    r = RebuiltFSM(3)
    # Two candidates committed to one S_I entry (1) must not make two children of v0.
    assert r.new_child_states("v0", [0, 1, 2, 1]) == [0, 1, 2]
    with pytest.raises(ValueError, match="two children with one important state"):
        r.expand([0, 1, 2, 1], rng)
    assert r.working_node == "v0" and r.children("v0") == []
    r.expand([0, 1, 2], rng)
    assert sorted(r.graph.nodes[c]["state"] for c in r.children("v0")) == [0, 1, 2]
    # A reopened node keeps its children: only states it has no child for are new.
    assert r.new_child_states("v0", [2, 3, 0, 3]) == [3]


def test_a_changed_choice_of_next_states_starts_the_count_again():
    r = RebuiltFSM(3)
    r.record_trajectories(2)
    assert r.since_change == 2
    assert not r.record_decision([])  # no choice before and none now
    assert r.record_decision([5, 2]) and r.decision == (2, 5) and r.since_change == 0
    r.record_trajectories(3)
    assert not r.record_decision([2, 5]) and r.since_change == 3
    assert r.record_decision([2]) and r.since_change == 0
    back = RebuiltFSM.from_json(json.loads(json.dumps(r.to_json())))
    assert back.decision == (2,) and back.since_change == 0
    # a new working node starts with no choice
    r.expand([7], np.random.default_rng(0))
    assert r.decision == () and r.since_change == 0
    # runs saved before the rule: the count is the node's conditioned trajectories
    r.record_trajectories(4)
    old = r.to_json()
    del old["since_change"], old["decision"]
    back = RebuiltFSM.from_json(old)
    assert back.since_change == 4 and back.decision == ()


def test_a_deferred_node_goes_back_to_the_frontier_with_its_count():
    rng = np.random.default_rng(0)
    r = RebuiltFSM(3)
    assert not r.defer(rng) and r.working_node == "v0"  # alone in the frontier
    r.expand([0, 1], rng)
    first = r.working_node
    r.record_trajectories(5)
    assert r.record_discovery([4])
    assert r.defer(rng)
    assert r.working_node not in (first, None) and sorted(r.frontier) == ["n1", "n2"]
    assert r.deferred == {first: 5} and r.discovered[first] == [] and r.conditioned_count == 0
    back = RebuiltFSM.from_json(json.loads(json.dumps(r.to_json())))
    assert back.deferred == {first: 5} and back.working_node == r.working_node
    old = r.to_json()
    del old["deferred"]  # runs saved before node_turn_steps
    assert RebuiltFSM.from_json(old).deferred == {}
    r.record_trajectories(2)
    r.close_dead_end(rng)  # the other node: the deferred one works again, with its count
    assert r.working_node == first and r.conditioned_count == 5 and r.deferred == {}
    assert r.since_discovery == 0 and not r.stale
