"""A lean driver over Lark's own LALR tables, for the common case of a formula that parses.

Why not only ``Lark.parse``: Lark's generic LALR loop (``ParserState.feed_token``, its Token
objects, the parse-tree-builder callbacks) costs about 13 us per token, two thirds of the time
of parse + compile for a 7-subgoal formula. This driver runs the same grammar
(``grammars/tl.lark``), the same terminals and the same LALR table that Lark built from it, with
plain tuples and one reduce action per rule. It only ever accepts what Lark accepts: on any
lexing or parsing failure it returns ``None`` and :func:`gstlo_cli.tl.syntax.parse` lets Lark
parse the text again, so every error message still comes from Lark's own error reporting. The
property tests check that both paths give the same AST, source spans included.

Reduce actions, read from each rule of Lark's compiled grammar:

- a ``__*_star_*`` helper rule (Lark's expansion of ``(OP item)*``) collects its operands in a list;
- a ``?`` rule with one child passes the child through (Lark's inlining);
- ``then``/``alt``/``conj`` with a helper list build one n-ary node of all operands;
- ``atom: LPAR then RPAR`` gives the inner node the span of the parentheses.
"""

from __future__ import annotations

import re
from bisect import bisect_right

from lark import Lark
from lark.parsers.lalr_analysis import Shift

from gstlo_cli.tl.syntax import And, Formula, Or, Span, Symbol, Then, _replace_span

_NARY = {"then": Then, "alt": Or, "conj": And}
_POSITIONED = frozenset({"SYMBOL", "LPAR", "RPAR"})


_new_tuple = tuple.__new__  # Span(...) through NamedTuple.__new__ costs three times more

# reduce kinds
_SHIFT, _LIST_START, _LIST_EXTEND, _PASS, _NARY_NODE, _PARENS = range(6)


class FastParser:
    """Parses with Lark's LALR table; ``parse`` returns None where Lark must report an error."""

    def __init__(self, lark: Lark) -> None:
        conf = lark.lexer_conf
        terminals = sorted(
            conf.terminals,
            key=lambda t: (-t.priority, -t.pattern.max_width, -len(t.pattern.value), t.name),
        )
        self._ignore = frozenset(conf.ignore)
        self._regex = re.compile(
            "|".join(f"(?P<{t.name}>{t.pattern.to_regexp()})" for t in terminals)
        )
        table = lark.parser.parser.parser.parse_table
        (self._start,) = table.start_states.values()
        (self._end,) = table.end_states.values()
        # actions[s][terminal] -> (_SHIFT, next state) | (reduce kind, (size, origin, class));
        # gotos[s][nonterminal] -> next state
        self._actions: dict[int, dict[str, tuple]] = {}
        self._gotos: dict[int, dict[str, int]] = {}
        terminal_names = {t.name for t in conf.terminals} | {"$END"}
        for state, row in table.states.items():
            self._actions[state] = acts = {}
            self._gotos[state] = gotos = {}
            for name, (action, arg) in row.items():
                if name not in terminal_names:
                    assert action is Shift
                    gotos[name] = arg
                elif action is Shift:
                    acts[name] = (_SHIFT, arg)
                else:
                    how, size, origin, cls = self._reduce_of(arg)
                    acts[name] = (how, (size, origin, cls))

    @staticmethod
    def _reduce_of(rule) -> tuple[int, int, str, object]:
        """(kind, children, origin, node class) of one grammar rule."""
        origin = rule.origin.name
        names = [e.name for e in rule.expansion]
        n = len(names)
        if origin.startswith("__"):
            kind = _LIST_EXTEND if names[0] == origin else _LIST_START
            return kind, n, origin, None
        if n == 1 and rule.options.expand1:
            return _PASS, n, origin, None
        if origin in _NARY and n == 2:
            return _NARY_NODE, n, origin, _NARY[origin]
        if origin == "atom" and names == ["LPAR", "then", "RPAR"]:
            return _PARENS, n, origin, None
        raise ValueError(f"the fast parser does not know the rule {origin}: {' '.join(names)}")

    def _tokens(self, text: str):
        """(terminal, value, span) per token, or None where Lark's lexer must report an error.

        Only symbols and parentheses get a span (the AST keeps no operator positions).
        """
        ignore = self._ignore
        newlines = [i for i, c in enumerate(text) if c == "\n"] if "\n" in text else None
        pos = 0
        out = []
        for m in self._regex.finditer(text):
            start, end = m.span()
            if start != pos:  # a character no terminal matches
                return None
            pos = end
            kind = m.lastgroup
            if kind in ignore:
                continue
            if kind not in _POSITIONED:
                out.append((kind, None, None))
            elif newlines is None:
                span = _new_tuple(Span, (1, start + 1, 1, end + 1, start, end))
                out.append((kind, m.group(), span))
            else:
                line = bisect_right(newlines, start - 1)
                column = start - (newlines[line - 1] if line else -1)
                span = Span(line + 1, column, line + 1, column + end - start, start, end)
                out.append((kind, m.group(), span))
        if pos != len(text):
            return None
        out.append(("$END", None, None))
        return out

    def parse(self, text: str) -> Formula | None:
        tokens = self._tokens(text)
        if tokens is None:
            return None
        actions, gotos, end = self._actions, self._gotos, self._end
        # `state` is the top of the LALR stack; `below` holds the states under it.
        state = self._start
        below: list[int] = []
        values: list = []
        for kind, value, span in tokens:
            while True:
                action = actions[state].get(kind)
                if action is None:
                    return None
                how, arg = action
                if how == _SHIFT:
                    below.append(state)
                    state = arg
                    values.append(Symbol(value, span=span) if kind == "SYMBOL" else span)
                    break
                size, origin, cls = arg
                if how == _PASS:  # one child, passed through: the value stack is unchanged
                    state = gotos[below[-1]].get(origin)
                else:
                    children = values[-size:]
                    del values[-size:]
                    if how == _LIST_START:
                        node = [children[1]]
                    elif how == _LIST_EXTEND:
                        node = children[0]
                        node.append(children[2])
                    elif how == _NARY_NODE:
                        parts = (children[0], *children[1])
                        first, last = parts[0].span, parts[-1].span
                        node = cls(
                            parts,
                            span=_new_tuple(
                                Span,
                                (first[0], first[1], last[2], last[3], first[4], last[5]),
                            ),
                            depth=1 + max([p.depth for p in parts]),
                        )
                    else:  # _PARENS
                        left, inner, right = children
                        node = _replace_span(
                            inner,
                            _new_tuple(
                                Span, (left[0], left[1], right[2], right[3], left[4], right[5])
                            ),
                        )
                    values.append(node)
                    state = gotos[below[-size]].get(origin)
                    if size > 1:
                        del below[1 - size :]
                if state is None:
                    return None
                if kind == "$END" and state == end:
                    return values[-1]
        return None
