"""The monitor against a direct implementation of the paper's recursive definition (III-B)."""

from __future__ import annotations

import itertools
from functools import cache

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.lark import from_lark
from lark import Lark

from gstlo_cli.tl import (
    And,
    BatchMonitor,
    Formula,
    Or,
    Symbol,
    Then,
    compile_fsm,
    first_completion,
    fsm_size,
    language,
    parse,
    satisfiability,
)
from gstlo_cli.tl.syntax import grammar_text

SYMBOLS = ("a", "b", "c", "d")


def oracle_holds(formula: Formula, trace: tuple[frozenset, ...]) -> bool:
    """tau |= phi, written exactly as Section III-B of the paper defines it."""

    @cache
    def holds(node: Formula, i: int, n: int) -> bool:  # the sub-trace s_i..s_n, 0-based
        if isinstance(node, Symbol):
            return n - i + 1 >= 2 and node.name not in trace[i] and node.name in trace[n]
        if isinstance(node, Then):
            first, rest = node.parts[0], node.parts[1:]
            second = rest[0] if len(rest) == 1 else Then(rest)
            return any(holds(first, i, j) and holds(second, j, n) for j in range(i, n))
        if isinstance(node, Or):
            return any(holds(p, i, n) for p in node.parts)
        assert isinstance(node, And)
        # n-ary "all of them in any order" = some ordering of the parts in sequence
        return any(holds(Then(order), i, n) for order in itertools.permutations(node.parts))

    return holds(formula, 0, len(trace) - 1)


def oracle_first_completion(formula: Formula, trace) -> int | None:
    trace = tuple(frozenset(s) for s in trace)
    for n in range(2, len(trace) + 1):
        if oracle_holds(formula, trace[:n]):
            return n
    return None


def formulas(symbols=SYMBOLS, max_leaves=6):
    leaves = st.sampled_from(symbols).map(Symbol)

    def extend(children):
        parts = st.lists(children, min_size=2, max_size=3).map(tuple)
        return st.one_of(parts.map(Then), parts.map(Or), parts.map(And))

    return st.recursive(leaves, extend, max_leaves=max_leaves).filter(lambda f: fsm_size(f) <= 300)


traces = st.lists(st.frozensets(st.sampled_from(SYMBOLS), max_size=2), min_size=1, max_size=8)


@settings(max_examples=2500, deadline=None)
@given(formulas(), traces)
def test_monitor_agrees_with_the_recursive_definition(formula, trace):
    assert first_completion(formula, trace) == oracle_first_completion(formula, trace)


@settings(max_examples=300, deadline=None)
@given(formulas(), st.lists(traces, min_size=1, max_size=6))
def test_batch_monitor_agrees_with_the_oracle_run_by_run(formula, batch):
    fsm = compile_fsm(formula)
    monitor = BatchMonitor(fsm, len(batch), symbols=SYMBOLS)
    length = max(len(t) for t in batch)
    labels = np.zeros((length, len(batch), len(SYMBOLS)), dtype=bool)
    for b, trace in enumerate(batch):
        padded = list(trace) + [frozenset()] * (length - len(trace))
        for t, state in enumerate(padded):
            for s in state:
                labels[t, b, SYMBOLS.index(s)] = True
    monitor.reset(labels[0])
    got: list[int | None] = [None] * len(batch)
    for t in range(1, length):
        done = monitor.step(labels[t])
        for b in np.flatnonzero(done):
            assert got[b] is None
            got[b] = t + 1
    for b, trace in enumerate(batch):
        want = oracle_first_completion(formula, trace)
        # padding with empty states can only complete a run later than its trace ends
        assert got[b] == want or (want is None and got[b] is not None and got[b] > len(trace))


_generator_grammar = Lark(grammar_text(), parser="lalr")


_grammar_texts = from_lark(
    _generator_grammar,
    explicit={
        "SYMBOL": st.sampled_from(SYMBOLS),
        "WS": st.sampled_from([" ", "\t", "\n ", "  "]),
    },
)


@settings(max_examples=100, deadline=None)
@given(from_lark(_generator_grammar))
def test_any_text_of_the_grammar_parses_and_prints_back(text):
    formula = parse(text)
    assert parse(str(formula)) == formula
    assert str(parse(str(formula))) == str(formula)


@settings(max_examples=150, deadline=None)
@given(_grammar_texts, traces)
def test_formulas_from_the_grammar_agree_with_the_oracle(text, trace):
    formula = parse(text)
    assert parse(str(formula)) == formula
    if fsm_size(formula) <= 300:
        assert first_completion(formula, trace) == oracle_first_completion(formula, trace)


@settings(max_examples=300, deadline=None)
@given(formulas())
def test_satisfiable_iff_some_trace_completes(formula):
    """Satisfiable iff some word has no repeats; singleton traces witness it."""
    fsm = compile_fsm(formula)
    report = satisfiability(fsm)
    words = language(fsm, satisfiable_only=True)
    assert report.satisfiable == bool(words)
    for word in sorted(words)[:5]:
        trace = [frozenset()] + [frozenset({s}) for s in word]
        assert oracle_first_completion(formula, trace) is not None


def test_a_state_with_two_symbols_completes_at_most_one_subgoal():
    assert first_completion("a;b", [set(), {"a", "b"}]) is None
    assert first_completion("a;b", [set(), {"a", "b"}, {"a"}, {"b"}]) == 4
    assert first_completion("a|b", [set(), {"a", "b"}]) == 2


def test_a_first_state_that_holds_the_first_subgoal_cannot_complete_it():
    assert first_completion("a", [{"a"}, {"a"}]) is None
    assert first_completion("a", [{"a"}, set(), {"a"}]) is None
    assert first_completion("a", [set(), set(), {"a"}]) == 3


def test_binary_and_excludes_interleavings_that_nary_and_allows():
    trace = [set(), {"a"}, {"c"}, {"b"}]
    assert first_completion("a&b&c", trace) == 4
    assert first_completion("(a&b)&c", trace) is None
    assert language(compile_fsm("(a&b)&c")) == {
        ("a", "b", "c"),
        ("b", "a", "c"),
        ("c", "a", "b"),
        ("c", "b", "a"),
    }
