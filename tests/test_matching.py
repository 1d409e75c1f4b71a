"""Matching hand-made rebuilt FSMs to task FSMs, ambiguity included (DESIGN.md section 6)."""

from __future__ import annotations

import networkx as nx
import pytest

from gstlo_cli.ground.matching import (
    erase_states,
    grounding_accuracy,
    match,
    naming_accuracy,
    naming_ceiling,
    rank,
    symbol_orbits,
    trajectory_agreement,
)
from gstlo_cli.tl import compile_fsm


def tree(edges, leaves, frontier=()):
    """A rebuilt FSM: edges between node names, node name 'n<k>s<state>' carries state."""
    g = nx.DiGraph(initial="v0", accepting="vT")
    g.add_node("v0")
    g.add_node("vT")
    for u, w in edges:
        for n in (u, w):
            if n != "v0" and n not in g.nodes:
                g.add_node(n, state=int(n.split("s")[1]))
        g.add_edge(u, w)
    for leaf in leaves:
        g.add_edge(leaf, "vT")
    return g, set(frontier)


def test_sequence_is_named_uniquely():
    rebuilt = tree([("v0", "n1s0"), ("n1s0", "n2s1"), ("n2s1", "n3s2")], ["n3s2"])
    m = match([rebuilt], [compile_fsm("a;b;c")])
    assert m.labelings == [{0: "a", 1: "b", 2: "c"}]
    assert m.unambiguous and m.complete and m.exact
    assert m.named() == {"a": 0, "b": 1, "c": 2}


def test_or_branches_cannot_be_told_apart_and_say_so():
    rebuilt = tree([("v0", "n1s0"), ("n1s0", "n2s1"), ("n1s0", "n3s2")], ["n2s1", "n3s2"])
    m = match([rebuilt], [compile_fsm("l;(w|g)")])
    assert len(m.labelings) == 2
    assert m.candidates() == {"g": [1, 2], "l": [0], "w": [1, 2]}
    assert m.named() == {"l": 0}
    assert not m.unambiguous
    truth = {0: {"l"}, 1: {"w"}, 2: {"g"}}
    assert naming_accuracy(m, truth) == (1 + 1 / 3) / 2


def test_several_tasks_intersect_constraints():
    first = tree([("v0", "n1s0"), ("n1s0", "n2s1"), ("n1s0", "n3s2")], ["n2s1", "n3s2"])
    second = tree([("v0", "n1s1"), ("n1s1", "n2s0")], ["n2s0"])  # w;l
    m = match([first, second], [compile_fsm("l;(w|g)"), compile_fsm("w;l")])
    assert m.labelings == [{0: "l", 1: "w", 2: "g"}]
    assert m.unambiguous


def test_and_lattice_rebuilt_as_a_tree_matches():
    rebuilt = tree(
        [("v0", "n1s0"), ("v0", "n2s1"), ("n1s0", "n3s1"), ("n2s1", "n4s0")], ["n3s1", "n4s0"]
    )
    m = match([rebuilt], [compile_fsm("a&b")])
    assert sorted(map(sorted, (lab.items() for lab in m.labelings))) == [
        [(0, "a"), (1, "b")],
        [(0, "b"), (1, "a")],
    ]


def test_partial_rebuild_matches_prefixes():
    rebuilt = tree([("v0", "n1s0")], [], frontier={"n1s0"})
    m = match([rebuilt], [compile_fsm("a;(b|c)")])
    assert m.labelings == [{0: "a"}] and not m.complete
    assert m.candidates()["b"] == []


def test_wrong_structure_fits_nothing_and_weaker_reading_is_flagged():
    # v0 expanded with one child only, but the task starts with a choice of two symbols
    rebuilt = tree([("v0", "n1s0"), ("n1s0", "n2s1")], ["n2s1"])
    m = match([rebuilt], [compile_fsm("(a|b);c")])
    assert m.fits and not m.exact  # only as a subset of what may come next
    assert {lab[0] for lab in m.labelings} == {"a", "b"}
    impossible = tree([("v0", "n1s0"), ("n1s0", "n2s0")], ["n2s0"])  # a state twice in a row
    assert not match([impossible], [compile_fsm("a;b")]).fits


def test_trajectory_agreement_ranks_the_true_labeling_first():
    fsm = compile_fsm("a;b")
    # trajectories as the important states that hold per step
    trajs = [([[], [0], [], [1]], True), ([[], [1], [0]], False), ([[], [0], [0]], False)]
    assert trajectory_agreement({0: "a", 1: "b"}, fsm, trajs) == 1.0
    assert trajectory_agreement({0: "b", 1: "a"}, fsm, trajs) < 1.0
    rebuilt = tree([("v0", "n1s0"), ("n1s0", "n2s1")], ["n2s1"], frontier=())
    m = rank(match([rebuilt], [fsm]), [fsm], [trajs])
    assert m.best() == {0: "a", 1: "b"} and m.scores == [1.0]


def test_grounding_accuracy_counts_discovered_symbols():
    assert grounding_accuracy(["a", "b", "c"], [{"a"}, {"c"}, set()]) == 2 / 3
    assert grounding_accuracy(["a"], []) == 0.0


def test_completion_through_another_branch_is_part_of_the_story():
    # (a;b)|c: after a, a run may still complete on c. The learner's tree for it (as rebuilt in
    # a real run): v0 -> {s0, s1}; s0 a leaf; s1 -> {s2 (leaf), s0 (leaf)}. Only a = s1,
    # b = s2, c = s0 fits.
    rebuilt = tree(
        [("v0", "n1s0"), ("v0", "n2s1"), ("n2s1", "n3s2"), ("n2s1", "n4s0")],
        ["n1s0", "n3s2", "n4s0"],
    )
    m = match([rebuilt], [compile_fsm("(a;b)|c")])
    assert m.labelings == [{0: "c", 1: "a", 2: "b"}]
    assert m.exact and m.complete
    # without the c child under a, the tree is still a fitting (exact) reading: the task
    # language's own next symbol b is there
    rebuilt = tree([("v0", "n1s0"), ("v0", "n2s1"), ("n2s1", "n3s2")], ["n1s0", "n3s2"])
    assert match([rebuilt], [compile_fsm("(a;b)|c")]).labelings == [{0: "c", 1: "a", 2: "b"}]


def test_a_subgoal_that_does_not_help_is_not_a_child():
    from gstlo_cli.ground.matching import END, _Task

    task = _Task(compile_fsm("(a|c)&b"))
    assert task.following(()) == {"a", "b", "c"}
    assert task.following(("a",)) == {"b"}  # c after a completes nothing b would not
    assert task.following(("a", "b")) == {END}
    assert task.following(("b",)) == {"a", "c"}
    task = _Task(compile_fsm("(a;b)|(c;d)"))
    assert task.following(("a",)) == {"b", "c"}
    assert task.following(("a", "c")) == {"b", "d"}
    assert not task.is_prefix(("b",))


def test_word_monitor_agrees_with_the_trace_monitor():
    import random

    from gstlo_cli.ground.matching import _Task
    from gstlo_cli.tl import first_completion
    from gstlo_cli.tl.sampler import sample_tasks

    rng = random.Random(0)
    for formula in sample_tasks("abcd", 40, 4, seed=2):
        fsm = compile_fsm(formula)
        task = _Task(fsm)
        for _ in range(30):
            word = [rng.choice("abcd") for _ in range(rng.randint(1, 8))]
            word = tuple(x for i, x in enumerate(word) if i == 0 or x != word[i - 1])
            trace = [[]] + [[x] for x in word]
            at = first_completion(fsm, trace)
            assert task.run(word)[1] == (None if at is None else at - 1)


def test_following_stays_cheap_on_a_seven_symbol_and_task_and_says_when_it_guesses():
    """The search behind ``following`` is bounded; where it runs out it takes the symbol as
    observable (a looser upper bound, never a lost labeling) and says so."""
    import time

    from gstlo_cli.ground import matching
    from gstlo_cli.ground.matching import _Task

    task = _Task(compile_fsm("c&((e;d)|(a;g))&(b;f)"))
    start = time.perf_counter()
    for prefix in [(), ("c",), ("e",), ("c", "e"), ("b", "f"), ("a", "c")]:
        got = task.following(prefix)
        assert task.minimal_following.get(prefix, frozenset()) <= got
    assert time.perf_counter() - start < 60
    assert task.budget_hit
    # a short task never needs the bound
    small = _Task(compile_fsm("(a;b)|c"))
    assert small.following(("a",)) == {"b", "c"} and not small.budget_hit
    assert matching.EXTENDS_BUDGET > 0


def test_a_spurious_state_is_read_as_no_symbol():
    # a;b;c rebuilt with the cell before a (state 3) as an important state of its own: four
    # states for three symbols, so no one-to-one map fits; reading 3 as no symbol does.
    rebuilt = tree([("v0", "n1s3"), ("n1s3", "n2s0"), ("n2s0", "n3s1"), ("n3s1", "n4s2")], ["n4s2"])
    task = compile_fsm("a;b;c")
    assert not match([rebuilt], [task], erase=False).fits
    m = match([rebuilt], [task])
    # The chain alone cannot say which of its four states is the extra one: each is.
    assert m.erased == 1 and len(m.labelings) == 4
    assert {0: "a", 1: "b", 2: "c"} in m.labelings and {3: "a", 1: "b", 2: "c"} in m.labelings
    assert m.named() == {} and not m.unambiguous
    assert abs(naming_accuracy(m, {0: {"a"}, 1: {"b"}, 2: {"c"}, 3: set()}) - 0.5) < 1e-9
    # The stored runs can: one reached a from another side (without 3) and succeeded.
    runs = [([[], [3], [0], [1], [2]], True), ([[], [0], [], [1], [2]], True)]
    runs += [([[], [3], [1]], False)]
    rank(m, [task], [runs])
    assert m.best() == {0: "a", 1: "b", 2: "c"} and max(m.scores) == 1.0
    # Out of erasure budget after two of the four sets: what was found is kept, as truncated.
    cut = match([rebuilt], [task], max_erasures=2)
    assert cut.labelings == [{0: "a", 1: "b", 2: "c"}, {3: "a", 1: "b", 2: "c"}]
    assert cut.truncated and cut.erased == 1
    # More fits than asked for: the first ones, as truncated.
    few = match([rebuilt], [task], max_labelings=1)
    assert few.labelings == [{0: "a", 1: "b", 2: "c"}] and few.truncated
    assert not m.truncated
    # a labeling that fits as it is erases nothing
    plain = tree([("v0", "n1s0"), ("n1s0", "n2s1"), ("n2s1", "n3s2")], ["n3s2"])
    assert match([plain], [task]).erased == 0


def test_erasing_merges_siblings_and_keeps_ambiguity():
    # (a|b);c: v0 -> X -> a -> c and v0 -> a -> c, v0 -> b -> c. Without X the two a-nodes
    # are one; a and b still cannot be told apart.
    edges = [("v0", "n1s3"), ("n1s3", "n2s0"), ("n2s0", "n3s2"), ("v0", "n4s0"),
             ("n4s0", "n5s2"), ("v0", "n6s1"), ("n6s1", "n7s2")]  # fmt: skip
    graph, frontier = tree(edges, ["n3s2", "n5s2", "n7s2"])
    view, view_frontier = erase_states(graph, frontier, {3})
    states = {n: view.nodes[n].get("state") for n in view}
    children = {states[c]: c for c in view.successors("v0")}
    assert sorted(children) == [0, 1] and view_frontier == []
    # the two c-nodes under the merged a-node are one, joined to vT
    (c_node,) = view.successors(children[0])
    assert states[c_node] == 2 and list(view.successors(c_node)) == ["vT"]
    m = match([(graph, frontier)], [compile_fsm("(a|b);c")])
    assert m.erased == 1
    assert sorted(map(sorted, (lab.items() for lab in m.labelings))) == [
        [(0, "a"), (1, "b"), (2, "c")],
        [(0, "b"), (1, "a"), (2, "c")],
    ]
    assert m.named() == {"c": 2}


def test_erasing_a_node_of_the_frontier_puts_its_parent_back():
    graph, frontier = tree([("v0", "n1s3"), ("v0", "n2s0")], [], frontier=["n1s3", "n2s0"])
    view, view_frontier = erase_states(graph, frontier, {3})
    assert list(view.successors("v0")) == ["n2s0"]
    assert view_frontier == ["n2s0", "v0"]


def _agreement_step_by_step(labeling, fsm, trajectories):
    """The definition: the task monitor over every step of every trajectory."""
    from gstlo_cli.tl.monitor import Monitor

    agree = 0
    for states_per_step, success in trajectories:
        monitor = Monitor(fsm)
        completed_at = None
        for t, states in enumerate(states_per_step, start=1):
            labels = [labeling[s] for s in states if s in labeling]
            if t == 1:
                monitor.reset(labels)
            elif monitor.step(labels):
                completed_at = t
                break
        agree += (completed_at == len(states_per_step)) if success else (completed_at is None)
    return agree / len(trajectories)


def test_trajectory_agreement_equals_the_monitor_step_by_step():
    import numpy as np

    rng = np.random.default_rng(0)
    for formula in ("a;b;c", "(a|b);c", "a&b&c", "(a;b)|c", "a;(b|c)&d"):
        fsm = compile_fsm(formula)
        trajectories = []
        for _ in range(300):
            n = int(rng.integers(1, 14))
            # mostly single states, some empty steps, repeats, and two states at once
            steps = []
            for _ in range(n):
                u = rng.random()
                if u < 0.35:
                    steps.append([])
                elif u < 0.45 and steps:
                    steps.append(list(steps[-1]))
                elif u < 0.5:
                    steps.append(sorted({int(rng.integers(0, 6)), int(rng.integers(0, 6))}))
                else:
                    steps.append([int(rng.integers(0, 6))])
            trajectories.append((steps, bool(rng.random() < 0.5)))
        symbols = sorted(set(formula) - set(";|&()"))
        for _ in range(20):
            states = rng.permutation(6)[: len(symbols) + 1].tolist()
            labeling = dict(zip(states, [*symbols, symbols[0]][: len(states)], strict=True))
            labeling.pop(states[-1]) if rng.random() < 0.5 else None
            want = _agreement_step_by_step(labeling, fsm, trajectories)
            assert trajectory_agreement(labeling, fsm, trajectories) == want, (formula, labeling)


def _fits_by_definition(task, tree_nodes, labeling, exact):
    """The module docstring's conditions, every node checked on a whole labeling."""
    from gstlo_cli.ground.matching import END

    for node in tree_nodes:
        prefix = tuple(labeling[s] for s in node.path)
        if not task.is_prefix(prefix) or (node.accepting and not task.is_word(prefix)):
            return False
        if node.expanded:
            after = {labeling[s] for s in node.children} | ({END} if node.accepting else set())
            if not after <= task.following(prefix):
                return False
            if exact and (not after or not task.minimal_following.get(prefix, set()) <= after):
                return False
    return True


def _random_rebuilt(rng, fsm, n_states):
    """A tree grown from task words read through a random map, sometimes disturbed."""
    from gstlo_cli.tl.fsm import language

    words = sorted(language(fsm, satisfiable_only=True))
    symbols = sorted({x for w in words for x in w})
    state_of = dict(zip(symbols, rng.permutation(n_states).tolist(), strict=False))
    g = nx.DiGraph(initial="v0", accepting="vT")
    g.add_nodes_from(["v0", "vT"])
    frontier = set()
    for k in range(int(rng.integers(1, 4))):
        word = list(words[int(rng.integers(len(words)))])
        if rng.random() < 0.3:  # a spurious state on the way, or a cut word
            word.insert(int(rng.integers(len(word) + 1)), None)
        cut = len(word) if rng.random() < 0.7 else int(rng.integers(1, len(word) + 1))
        node = "v0"
        for x in word[:cut]:
            state = state_of[x] if x is not None else n_states - 1
            child = next((c for c in g.successors(node) if g.nodes[c].get("state") == state), None)
            if child is None:
                child = f"n{g.number_of_nodes()}k{k}"
                g.add_node(child, state=state)
                g.add_edge(node, child)
            node = child
            if rng.random() < 0.15:
                frontier.add(node)
        if cut == len(word) and rng.random() < 0.9:
            g.add_edge(node, "vT")
        else:
            frontier.add(node)
    return g, frontier


def test_the_search_finds_exactly_the_labelings_the_definition_fits():
    """``match`` checks each node once, when its states are assigned; on random trees it must
    return every injective map that fits by the definition, in the same order."""
    import itertools

    import numpy as np

    from gstlo_cli.ground.matching import _task_of, _tree_view

    rng = np.random.default_rng(0)
    fitting_seen = 0
    for formula in ("a;b;c", "(a|b);c", "a&b&c", "(a;b)|c", "a;(b|c)&d", "(a&b;c)|d"):
        fsm = compile_fsm(formula)
        task = _task_of(fsm)
        symbols = tuple(sorted(task.symbols))
        for _ in range(40):
            g, frontier = _random_rebuilt(rng, fsm, len(symbols) + 1)
            for exact in (True, False):
                got = match([(g, frontier)], [fsm], exact_children=exact, erase=False)
                nodes = _tree_view(g, frontier)
                maps = [
                    dict(zip(got.states, perm, strict=True))
                    for perm in itertools.permutations(symbols, len(got.states))
                ]
                want = [lab for lab in maps if _fits_by_definition(task, nodes, lab, exact)]
                assert got.labelings == want, (formula, sorted(g.edges), frontier, exact)
                fitting_seen += bool(want)
    assert fitting_seen > 50  # the random trees do fit, often enough to test the search


def test_naming_ceiling_of_hand_picked_tasks():
    def ceiling(*tasks):
        return naming_ceiling([compile_fsm(t) for t in tasks])

    assert ceiling("a;b") == 1.0
    assert ceiling("l;(w|g)") == pytest.approx(2 / 3)
    assert ceiling("a&b&c") == pytest.approx(1 / 3)
    # a renaming that moves two symbols at once: no single swap keeps the language
    orbits = symbol_orbits([compile_fsm("(a;b)|(c;d)")])
    assert orbits["a"] == {"a", "c"} and orbits["b"] == {"b", "d"}
    assert ceiling("(a;b)|(c;d)") == 0.5
    # several tasks: one renaming must keep them all (DESIGN.md 6: ambiguity goes away)
    assert ceiling("l;(w|g)", "w;l") == 1.0
    assert ceiling("(f|a|d)&((b|g|c);e)") == pytest.approx(3 / 7)


@pytest.mark.parametrize("seed", range(12))
def test_naming_ceiling_equals_brute_force_over_all_renamings(seed):
    """The oracle: every permutation of the symbols, kept when it maps each language onto
    itself; the ceiling is the mean fraction of symbols such a renaming leaves in place."""
    import itertools
    import random

    from gstlo_cli.tl.fsm import language, symbols_of
    from gstlo_cli.tl.sampler import sample_task

    rng = random.Random(seed)
    symbols = list("abcde")[: rng.choice([3, 4, 5])]
    fsms = [
        compile_fsm(sample_task(rng, symbols, rng.randint(2, len(symbols))))
        for _ in range(rng.choice([1, 1, 2]))
    ]
    used = sorted(set().union(*(symbols_of(f) for f in fsms)))
    langs = [language(f, satisfiable_only=True) for f in fsms]
    kept = []
    for perm in itertools.permutations(used):
        sigma = dict(zip(used, perm, strict=True))
        if all({tuple(sigma[s] for s in w) for w in lang} == lang for lang in langs):
            kept.append(sigma)
    expected = sum(sum(sigma[x] == x for x in used) / len(used) for sigma in kept) / len(kept)
    assert naming_ceiling(fsms) == pytest.approx(expected)
    orbits = symbol_orbits(fsms)
    for x in used:
        assert orbits[x] == {sigma[x] for sigma in kept}
