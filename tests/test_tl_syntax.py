"""Parsing, printing, FSM shapes, task files and the sampler."""

from __future__ import annotations

import time

import networkx as nx
import pytest

from gstlo_cli.tl import (
    And,
    FormulaSyntaxError,
    FormulaTooLargeError,
    Or,
    Symbol,
    Then,
    compile_fsm,
    language,
    parse,
    satisfiability,
    symbols_of,
)
from gstlo_cli.tl.sampler import sample_tasks
from gstlo_cli.tl.tasks import TaskFileError, load_tasks, read_task_argument

a, b, c, d = (Symbol(s) for s in "abcd")


@pytest.mark.parametrize(
    ("text", "tree"),
    [
        ("a", a),
        ("a;b;c", Then((a, b, c))),
        ("(a;b);c", Then((Then((a, b)), c))),
        ("a&b|c;d", Then((Or((And((a, b)), c)), d))),
        ("a ∨ b ∧ c", Or((a, And((b, c))))),
        ("a&b&c", And((a, b, c))),
        ("(a&b)&c", And((And((a, b)), c))),
        ("  (\n a )  ", a),
    ],
)
def test_parse_precedence_and_chains(text, tree):
    assert parse(text) == tree
    assert parse(str(parse(text))) == tree


def test_positions_are_kept_and_ignored_by_equality():
    f = parse("a ; bb")
    assert f.parts[1].span.column == 5 and f.parts[1].span.end_column == 7
    assert parse("a;bb") == f


@pytest.mark.parametrize(
    ("text", "line", "column", "fragment"),
    [
        ("", 1, 1, "empty formula"),
        ("a;", 1, 3, "unexpected end of formula; expected a symbol or '('"),
        ("(a|b", 1, 5, "expected ')'"),
        ("a;;b", 1, 3, "unexpected ';'"),
        ("A;b", 1, 1, "symbols are lowercase"),
        ("a b", 1, 3, "unexpected symbol 'b'"),
        ("a;(b|)", 1, 6, "unexpected ')'"),
        ("a;\nb)", 2, 2, "expected end of input"),
    ],
)
def test_syntax_errors_say_where_and_what(text, line, column, fragment):
    with pytest.raises(FormulaSyntaxError) as info:
        parse(text)
    err = info.value
    assert (err.line, err.column) == (line, column)
    assert fragment in str(err)
    caret_line = str(err).splitlines()[-1]
    assert caret_line.index("^") == column + 1  # two spaces of indent


def test_large_and_deep_formulas_parse_quickly():
    start = time.perf_counter()
    chain = parse(";".join(["a", "b"] * 5000))
    assert len(chain.parts) == 10_000
    assert parse("(" * 1000 + "a" + ")" * 1000) == a
    nested = "a"
    for _ in range(1000):
        nested = f"(b;{nested})|c"
    deep = parse(nested)
    assert parse(str(deep)) == deep
    assert compile_fsm(deep).number_of_nodes() == 2 + 2001
    assert time.perf_counter() - start < 20
    with pytest.raises(FormulaSyntaxError, match="levels deep"):
        parse("(a;" * 6000 + "b" + ")" * 6000)


def test_huge_and_is_refused_not_built():
    with pytest.raises(FormulaTooLargeError, match="2\\^\\(k-1\\)"):
        compile_fsm("&".join(f"s{i}" for i in range(40)))


def test_fsm_shape_of_the_paper_example():
    fsm = compile_fsm("l;(w|g)")
    assert fsm.graph["initial"] == "v0" and fsm.graph["accepting"] == "vT"
    assert nx.is_directed_acyclic_graph(fsm)
    assert language(fsm) == {("l", "w"), ("l", "g")}
    assert symbols_of(fsm) == ("g", "l", "w")


def test_nary_and_builds_the_subset_lattice_with_copies():
    fsm = compile_fsm("a&b&c")
    assert fsm.number_of_nodes() == 2 + 3 * 4
    assert len(language(fsm)) == 6
    nested = compile_fsm("(a;b)&c")
    assert language(nested) == {("a", "b", "c"), ("c", "a", "b")}


def test_unsatisfiable_formulas_are_detected():
    assert not satisfiability(compile_fsm("a;a")).satisfiable
    assert not satisfiability(compile_fsm("a&a")).satisfiable
    partly = satisfiability(compile_fsm("(a;a)|b"))
    assert partly.satisfiable and partly.dead_edges and partly.dead_nodes
    assert any("a;a" in r for r in partly.reasons())
    assert satisfiability(compile_fsm("a;b;a")).satisfiable


def test_task_files(tmp_path):
    path = tmp_path / "tasks.txt"
    path.write_text("# tasks\n\na;b   # first\n  c|d\n")
    tasks = load_tasks(path)
    assert [str(t.formula) for t in tasks] == ["a;b", "c|d"]
    assert [t.line for t in tasks] == [3, 4]
    path.write_text("a;b\n\na;;b\n")
    with pytest.raises(FormulaSyntaxError) as info:
        load_tasks(path)
    assert str(info.value).startswith(f"{path}:3:3:")
    path.write_text("# nothing\n")
    with pytest.raises(TaskFileError, match="holds no task"):
        load_tasks(path)
    with pytest.raises(TaskFileError, match="no such task file"):
        read_task_argument(str(tmp_path / "missing.txt"))
    assert str(read_task_argument("a;b")[0].formula) == "a;b"


def test_sampler_is_reproducible_satisfiable_and_sized():
    first = sample_tasks("abcd", 6, 4, seed=0)
    assert [str(t) for t in first] == [str(t) for t in sample_tasks("abcd", 6, 4, seed=0)]
    assert [str(t) for t in first] != [str(t) for t in sample_tasks("abcd", 6, 4, seed=1)]
    assert len({str(t) for t in first}) == 6
    for task in first + sample_tasks("abcdefg", 20, 7, seed=3):
        leaves = [n for n in _walk(task) if isinstance(n, Symbol)]
        assert len(leaves) in (4, 7)
        assert satisfiability(compile_fsm(task)).satisfiable
    repeated = sample_tasks("ab", 5, 5, seed=0)
    assert all(satisfiability(compile_fsm(t)).satisfiable for t in repeated)
    unseen = sample_tasks("abcd", 6, 4, seed=0, exclude=first[:3])
    assert not {str(t) for t in unseen} & {str(t) for t in first[:3]}


def _walk(f):
    from gstlo_cli.tl.syntax import walk

    return walk(f)


# --- the lean LALR driver and the direct graph construction (speed work of issue 2) ---------

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra.lark import from_lark  # noqa: E402
from lark import Lark  # noqa: E402

from gstlo_cli.tl.syntax import _fast_parser, grammar_text, walk  # noqa: E402

_texts = from_lark(
    Lark(grammar_text(), parser="lalr"),
    explicit={
        "SYMBOL": st.sampled_from(["a", "b", "c", "d1", "e_x"]),
        "WS": st.sampled_from([" ", "\t", "\n ", "  \n\n", "\r\n"]),
    },
)


def _shape(formula):
    return [(type(n).__name__, n.span, n.depth) for n in walk(formula)]


@settings(max_examples=120, deadline=None)
@given(_texts)
def test_fast_driver_and_graph_match_lark_and_the_reference(text):
    # one generated text serves both checks: generating from the grammar is the slow part
    fast = _fast_parser().parse(text)
    lark = parse(text, lark_only=True)
    assert fast is not None
    assert fast == lark
    assert _shape(fast) == _shape(lark)
    if fsm_size_ok(fast):
        got = compile_fsm(fast)
        assert _layout(got) == _layout(_reference_fsm(fast))
        # the graph is an ordinary DiGraph: editing it keeps successors and predecessors in step
        got.add_edge("v0", "vT", note=1)
        assert got.pred["vT"]["v0"] is got.succ["v0"]["vT"]
        got.remove_node("v0")
        assert all("v0" not in got.pred[n] for n in got)


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet="ab;|&()∧∨ \nA1_", max_size=14))
def test_fast_driver_accepts_only_what_lark_accepts(text):
    fast = _fast_parser().parse(text)
    try:
        lark = parse(text, lark_only=True)
    except FormulaSyntaxError:
        assert fast is None
    else:
        assert fast is None or (fast == lark and _shape(fast) == _shape(lark))


@pytest.mark.parametrize("text", ["a;", "(a|b", "a;;b", "A;b", "a b", "a;(b|)", ")", "a)"])
def test_errors_are_lark_errors_whichever_path_runs(text):
    assert _fast_parser().parse(text) is None
    with pytest.raises(FormulaSyntaxError) as fast:
        parse(text)
    with pytest.raises(FormulaSyntaxError) as lark:
        parse(text, lark_only=True)
    assert str(fast.value) == str(lark.value)


def _reference_fsm(formula) -> nx.DiGraph:
    """The FSM built node by node with networkx's public API (the definition, slowly)."""
    graph = nx.DiGraph(initial="v0", accepting="vT", formula=str(formula))
    graph.add_node("v0")
    count = [0]

    def build(node):
        if isinstance(node, Symbol):
            count[0] += 1
            name = f"v{count[0]}"
            graph.add_node(name, symbol=node.name)
            return [name], [name]
        if isinstance(node, Then):
            entries, exits = build(node.parts[0])
            for part in node.parts[1:]:
                part_entries, part_exits = build(part)
                graph.add_edges_from((u, w) for u in exits for w in part_entries)
                exits = part_exits
            return entries, exits
        if isinstance(node, Or):
            pairs = [build(p) for p in node.parts]
            return [n for e, _ in pairs for n in e], [n for _, x in pairs for n in x]
        k = len(node.parts)
        exits_of = {0: []}
        entries = []
        for subset in sorted(range(2**k - 1), key=lambda s: (bin(s).count("1"), s)):
            for i in range(k):
                if subset >> i & 1:
                    continue
                part_entries, part_exits = build(node.parts[i])
                if subset == 0:
                    entries += part_entries
                else:
                    graph.add_edges_from((u, w) for u in exits_of[subset] for w in part_entries)
                exits_of.setdefault(subset | 1 << i, []).extend(part_exits)
        return entries, exits_of[2**k - 1]

    entries, exits = build(formula)
    graph.add_edges_from(("v0", w) for w in entries)
    graph.add_node("vT")
    graph.add_edges_from((u, "vT") for u in exits)
    return graph


def _layout(graph):
    return (
        list(graph.nodes(data=True)),
        list(graph.edges(data=True)),
        {n: list(graph.predecessors(n)) for n in graph},
        dict(graph.graph),
    )


def fsm_size_ok(formula) -> bool:
    from gstlo_cli.tl import fsm_size

    return fsm_size(formula) <= 400


def test_sampled_7_subgoal_formulas_compile_to_the_reference_graph():
    for task in sample_tasks("abcdefg", 200, 7, seed=5):
        assert _layout(compile_fsm(task)) == _layout(_reference_fsm(task))
