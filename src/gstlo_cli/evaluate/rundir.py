"""Run directories: atomic writes, JSON lines, and reading back what a run wrote (DESIGN.md 8).

Every file is written to a temporary name beside it and renamed into place, so a run killed at
any moment leaves either the old or the new file, never half of one. Loading never executes
code from a run: configs are TOML/JSON, checkpoints load with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO


class RunDirError(ValueError):
    """A run directory that is missing, damaged, or not a gstlo run."""


@contextlib.contextmanager
def _atomic_file(path: Path) -> Iterator[BinaryIO]:
    """A file opened for writing under a temporary name, renamed to ``path`` once it is
    written and synced; removed, and ``path`` left as it was, if writing fails."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(path)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    with _atomic_file(path) as f:
        f.write(data)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, default=_jsonable) + "\n")


def _jsonable(value: Any) -> Any:
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, set | frozenset):
        return sorted(value)
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON-able: {type(value).__name__}")


def atomic_torch_save(path: Path, state: Any) -> None:
    """``torch.save`` straight into the temporary file: a checkpoint with MiniHack's buffers
    holds up to 4 GiB of images, and a copy in memory first would double that."""
    import torch

    with _atomic_file(path) as f:
        torch.save(state, f)


def append_jsonl(path: Path, record: dict[str, Any]) -> None:
    """Append one JSON line (a line is written whole with one write call)."""
    line = json.dumps(record, default=_jsonable) + "\n"
    with open(path, "a", encoding="utf-8") as f:
        f.write(line)
        f.flush()


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """Records of a JSON-lines file; a torn last line (a killed run) is skipped."""
    out = []
    if not Path(path).exists():
        return out
    for number, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            if number == len(Path(path).read_text(encoding="utf-8").splitlines()):
                break
            raise RunDirError(f"{path}:{number}: not a JSON line") from None
    return out


def read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RunDirError(f"{path}: missing ({what})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RunDirError(f"{path}: damaged {what}: {exc}") from None


def load_checkpoint(path: Path) -> Any:
    """A checkpoint, loaded without executing code (``weights_only=True``)."""
    import pickle

    import torch

    try:
        return torch.load(Path(path), map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise RunDirError(f"{path}: no checkpoint") from None
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError) as exc:
        raise RunDirError(f"{path}: damaged or foreign checkpoint ({exc})") from None
