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
