"""The formula language of gstlo: parse -> AST -> FSM; the monitor; the task sampler.

This package imports nothing else of gstlo (DESIGN.md sections 2-3, paper Section III-B).
The monitor (and with it numpy) loads on first use, so that ``gstlo fsm`` starts fast.
"""

from typing import TYPE_CHECKING

from gstlo_cli.tl.fsm import (
    ACCEPTING,
    INITIAL,
    FormulaTooLargeError,
    Satisfiability,
    accepting_node,
    compile_fsm,
    fsm_size,
    initial_node,
    language,
    satisfiability,
    symbols_of,
)
from gstlo_cli.tl.syntax import (
    And,
    Formula,
    FormulaSyntaxError,
    Or,
    Span,
    Symbol,
    Then,
    as_formula,
    parse,
)

__all__ = [
    "ACCEPTING",
    "INITIAL",
    "And",
    "BatchMonitor",
    "Formula",
    "FormulaSyntaxError",
    "FormulaTooLargeError",
    "Monitor",
    "Or",
    "Satisfiability",
    "Span",
    "Symbol",
    "Then",
    "accepting_node",
    "as_formula",
    "compile_fsm",
    "first_completion",
    "fsm_size",
    "initial_node",
    "language",
    "parse",
    "satisfiability",
    "symbols_of",
]

_LAZY = {"BatchMonitor", "Monitor", "first_completion"}

if TYPE_CHECKING:
    from gstlo_cli.tl.monitor import BatchMonitor, Monitor, first_completion


def __getattr__(name: str):
    if name in _LAZY:
        from gstlo_cli.tl import monitor

        return getattr(monitor, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
