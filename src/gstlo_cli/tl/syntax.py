"""The formula language: grammar loading, the AST, ``parse`` and its errors (DESIGN.md section 2).

The grammar is ``grammars/tl.lark`` (shipped in the wheel as ``gstlo_cli/grammars/tl.lark``).
Parsing uses Lark's LALR parser with an in-line transformer, so the AST is built during the
parse without recursion: 1,000 nested parentheses or a 10,000-symbol chain parse in milliseconds.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from typing import NamedTuple

from lark import Lark, Token, Transformer
from lark.exceptions import UnexpectedCharacters, UnexpectedEOF, UnexpectedInput, UnexpectedToken

#: Formulas nested deeper than this are refused with a clear error (the AST walkers recurse).
MAX_DEPTH = 5000

# The AST walkers (str, compile) recurse once per nesting level; leave them head room.
if sys.getrecursionlimit() < 4 * MAX_DEPTH + 1000:
    sys.setrecursionlimit(4 * MAX_DEPTH + 1000)


class Span(NamedTuple):
    """Where a piece of a formula is in its source text (1-based lines and columns)."""

    line: int
    column: int
    end_line: int
    end_column: int
    start: int
    end: int


@dataclass(frozen=True)
class Formula:
    """Base class of formula nodes. Equality and hashing ignore source positions."""

    span: Span | None = field(default=None, compare=False, repr=False, kw_only=True)
    depth: int = field(default=1, compare=False, repr=False, kw_only=True)

    #: Binding strength: a child binding no tighter than its parent needs parentheses.
    precedence = 3
    operator = ""

    def __str__(self) -> str:
        return to_text(self)


@dataclass(frozen=True)
class Symbol(Formula):
    """A subgoal symbol ``g``: holds on s_1..s_n iff n >= 2, g not in L(s_1), g in L(s_n)."""

    name: str


@dataclass(frozen=True)
class _Nary(Formula):
    parts: tuple[Formula, ...]


@dataclass(frozen=True)
class Then(_Nary):
    """``p1 ; p2 ; ...``: each part completes before the next starts (boundary states shared)."""

    precedence = 0
    operator = ";"


@dataclass(frozen=True)
class Or(_Nary):
    """``p1 | p2 | ...``: any one part."""

    precedence = 1
    operator = "|"


@dataclass(frozen=True)
class And(_Nary):
    """``p1 & p2 & ...``: all parts, in any order (the subset lattice); binary ``&`` is the
    paper's ``(p;q) | (q;p)``."""

    precedence = 2
    operator = "&"


def to_text(formula: Formula) -> str:
    """Text that parses back to an equal formula, with the fewest parentheses needed."""
    if type(formula) is Symbol:
        return formula.name
    assert isinstance(formula, _Nary)
    precedence = formula.precedence
    pieces = []
    for part in formula.parts:
        if type(part) is Symbol:
            pieces.append(part.name)
        elif part.precedence <= precedence:
            pieces.append(f"({to_text(part)})")
        else:
            pieces.append(to_text(part))
    return formula.operator.join(pieces)


def walk(formula: Formula):
    """Every node of ``formula``, parents before children."""
    stack = [formula]
    while stack:
        node = stack.pop()
        yield node
        if isinstance(node, _Nary):
            stack.extend(reversed(node.parts))


class FormulaSyntaxError(ValueError):
    """A formula that does not parse. ``str()`` gives the whole message with a caret line."""

    def __init__(
        self,
        message: str,
        text: str,
        line: int,
        column: int,
        expected: tuple[str, ...] = (),
        source: str | None = None,
    ) -> None:
        self.reason = message
        self.text = text
        self.line = line
        self.column = column
        self.expected = expected
        self.source = source
        super().__init__(self._render())

    def _render(self) -> str:
        where = f"{self.source}:" if self.source else ""
        head = f"{where}{self.line}:{self.column}: {self.reason}"
        if self.expected:
            head += f"; expected {_join_or(self.expected)}"
        lines = self.text.splitlines() or [""]
        src = lines[self.line - 1] if 0 < self.line <= len(lines) else ""
        # Long lines: show a window around the error so the caret stays readable.
        col = self.column - 1
        start = max(0, col - 60)
        shown = src[start : col + 60]
        prefix = "..." if start > 0 else ""
        suffix = "..." if col + 60 < len(src) else ""
        caret = " " * (len(prefix) + col - start) + "^"
        return f"{head}\n  {prefix}{shown}{suffix}\n  {caret}"

    def with_source(self, source: str, line_offset: int = 0) -> FormulaSyntaxError:
        """The same error, located in a file (``source``) at a line offset."""
        return FormulaSyntaxError(
            self.reason, self.text, self.line + line_offset, self.column, self.expected, source
        )


_TERMINAL_NAMES = {
    "SYMBOL": "a symbol",
    "LPAR": "'('",
    "RPAR": "')'",
    "THEN": "';'",
    "OR": "'|'",
    "AND": "'&'",
    "$END": "end of input",
}


def _join_or(items: tuple[str, ...]) -> str:
    if len(items) <= 1:
        return "".join(items)
    return ", ".join(items[:-1]) + " or " + items[-1]


def _describe_expected(names) -> tuple[str, ...]:
    order = list(_TERMINAL_NAMES)
    known = sorted({n for n in names if n in _TERMINAL_NAMES}, key=lambda n: order.index(n))
    return tuple(_TERMINAL_NAMES[n] for n in known)


def _token_span(tok: Token) -> Span:
    return Span(tok.line, tok.column, tok.end_line, tok.end_column, tok.start_pos, tok.end_pos)


def _span_of(item) -> Span | None:
    return _token_span(item) if isinstance(item, Token) else item.span


def _join_spans(first: Span | None, last: Span | None) -> Span | None:
    if first is None or last is None:
        return first or last
    return Span(first.line, first.column, last.end_line, last.end_column, first.start, last.end)


class _Build(Transformer):
    """Builds the AST during the LALR parse (in-line, no recursion)."""

    def SYMBOL(self, tok: Token) -> Symbol:  # noqa: N802 (Lark's terminal callback name)
        return Symbol(str(tok), span=_token_span(tok))

    def _nary(self, cls, children) -> Formula:
        parts = tuple(c for c in children if isinstance(c, Formula))
        span = _join_spans(_span_of(children[0]), _span_of(children[-1]))
        depth = 1 + max(p.depth for p in parts)
        return cls(parts, span=span, depth=depth)

    def then(self, children):
        return self._nary(Then, children)

    def alt(self, children):
        return self._nary(Or, children)

    def conj(self, children):
        return self._nary(And, children)

    def atom(self, children):
        # "(" inner ")": parentheses group; the inner node keeps its own identity.
        inner = children[1]
        span = _join_spans(_token_span(children[0]), _token_span(children[2]))
        return _replace_span(inner, span)


def _replace_span(node: Formula, span: Span | None) -> Formula:
    if isinstance(node, Symbol):
        return Symbol(node.name, span=span, depth=node.depth)
    assert isinstance(node, _Nary)
    return type(node)(node.parts, span=span, depth=node.depth)


def grammar_text() -> str:
    """The grammar, read from the installed package data."""
    return resources.files("gstlo_cli").joinpath("grammars", "tl.lark").read_text("utf-8")


@lru_cache(maxsize=1)
def _parser() -> Lark:
    # cache=True keeps the built LALR tables in the temp directory (keyed by the grammar's
    # hash), which saves most of a command's start-up time.
    return Lark(
        grammar_text(),
        parser="lalr",
        lexer="basic",
        transformer=_Build(),
        maybe_placeholders=False,
        cache=True,
    )


@lru_cache(maxsize=1)
def _fast_parser():
    from gstlo_cli.tl._lalr import FastParser

    return FastParser(_parser())


def _position_of_end(text: str) -> tuple[int, int]:
    lines = text.split("\n")
    return len(lines), len(lines[-1]) + 1


def parse(text: str, *, lark_only: bool = False) -> Formula:
    """Parse ``text`` into a :class:`Formula`; raise :class:`FormulaSyntaxError` when it fails.

    ``lark_only`` skips the lean LALR driver of :mod:`gstlo_cli.tl._lalr` and runs Lark's own
    parse loop (the tests compare the two).
    """
    if not isinstance(text, str):
        raise TypeError(f"parse() takes a string, not {type(text).__name__}")
    if not text.strip():
        line, column = _position_of_end(text)
        raise FormulaSyntaxError("empty formula", text, line, column, ("a symbol", "'('"))
    # The lean driver over Lark's table does the common case; Lark itself parses (and reports)
    # whatever the driver does not accept, so errors always come from Lark.
    tree = None if lark_only else _fast_parser().parse(text)
    if tree is None:
        try:
            tree = _parser().parse(text)
        except UnexpectedInput as exc:
            raise _syntax_error(exc, text) from None
    if tree.depth > MAX_DEPTH:
        span = tree.span or Span(1, 1, 1, 1, 0, 0)
        raise FormulaSyntaxError(
            f"formula nests {tree.depth} levels deep; at most {MAX_DEPTH} are supported",
            text,
            span.line,
            span.column,
        )
    return tree


def _balanced(expected, text: str, pos: int | None) -> set[str]:
    """Drop what the LALR state allows but the parentheses so far rule out."""
    names = set(expected)
    depth = text[: len(text) if pos is None else pos].count("(") - text[:pos].count(")")
    if depth <= 0:
        names.discard("RPAR")
    else:
        names.discard("$END")
    return names


def _syntax_error(exc: UnexpectedInput, text: str) -> FormulaSyntaxError:
    if isinstance(exc, UnexpectedCharacters):
        char = text[exc.pos_in_stream] if exc.pos_in_stream < len(text) else ""
        if char.isupper():
            reason = f"unexpected character {char!r} (symbols are lowercase: [a-z][a-z0-9_]*)"
        else:
            reason = f"unexpected character {char!r}"
        return FormulaSyntaxError(
            reason, text, exc.line, exc.column, _describe_expected(exc.allowed or ())
        )
    if isinstance(exc, UnexpectedToken):
        expected = _describe_expected(_balanced(exc.expected or (), text, exc.token.start_pos))
        if exc.token.type == "$END":
            line, column = _position_of_end(text)
            return FormulaSyntaxError("unexpected end of formula", text, line, column, expected)
        what = _TERMINAL_NAMES.get(exc.token.type, repr(str(exc.token)))
        if exc.token.type == "SYMBOL":
            what = f"symbol {str(exc.token)!r}"
        return FormulaSyntaxError(f"unexpected {what}", text, exc.line, exc.column, expected)
    if isinstance(exc, UnexpectedEOF):
        line, column = _position_of_end(text)
        expected = _describe_expected(exc.expected or ())
        return FormulaSyntaxError("unexpected end of formula", text, line, column, expected)
    line = getattr(exc, "line", 1) or 1
    column = getattr(exc, "column", 1) or 1
    return FormulaSyntaxError(str(exc), text, line, column)


def as_formula(formula_or_text: Formula | str) -> Formula:
    """Accept a formula or its text."""
    if isinstance(formula_or_text, Formula):
        return formula_or_text
    return parse(formula_or_text)
