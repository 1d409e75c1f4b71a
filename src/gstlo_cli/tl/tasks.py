"""Task files: one formula per line, ``#`` starts a comment, blank lines are ignored."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from gstlo_cli.tl.syntax import Formula, FormulaSyntaxError, parse


class TaskFileError(ValueError):
    """A task file that cannot be read or holds no task; names the file (and line)."""


@dataclass(frozen=True)
class Task:
    """A formula with where it came from (``source`` is a file path or ``None``)."""

    formula: Formula
    text: str
    source: str | None = None
    line: int | None = None

    def where(self) -> str:
        if self.source is None:
            return "the command line"
        return f"{self.source}:{self.line}"


def parse_tasks(text: str, source: str | None = None) -> list[Task]:
    """Tasks from the text of a task file; errors carry ``source:line:column``."""
    tasks = []
    for number, raw in enumerate(text.splitlines(), start=1):
        body = raw.split("#", 1)[0]
        if not body.strip():
            continue
        try:
            formula = parse(body)
        except FormulaSyntaxError as exc:
            raise exc.with_source(source or "<tasks>", line_offset=number - 1) from None
        tasks.append(Task(formula, body.strip(), source, number))
    return tasks


def load_tasks(path: str | Path) -> list[Task]:
    """Read a task file. Raises TaskFileError or FormulaSyntaxError (with file and line)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise TaskFileError(f"{path}: cannot read task file: {exc}") from None
    tasks = parse_tasks(text, str(path))
    if not tasks:
        raise TaskFileError(f"{path}: the file holds no task (only blank lines and comments)")
    return tasks


def read_task_argument(value: str) -> list[Task]:
    """A ``--task`` argument: an existing file is a task file, anything else is one formula."""
    path = Path(value)
    if path.is_file():
        return load_tasks(path)
    if value.endswith(".txt") and not path.exists():
        raise TaskFileError(f"{value}: no such task file")
    formula = parse(value)
    return [Task(formula, value.strip())]
