"""JSON output of the package: one conversion to JSON-ready values, one atomic writer.

Every JSON file the package writes (evaluation results, training config and summary, sweep
chunks and summary, reproduction results, benchmark output) goes through :func:`to_jsonable`,
so numpy scalars and arrays, paths and dataclasses become plain JSON values in one way.

Non-finite floats follow one of two policies, chosen by the file's reader:

- ``"null"`` (default): ``nan``/``inf`` become ``null`` and the text is strict JSON, for files
  read by people and by other tools (results, summaries, benchmark figures);
- ``"keep"``: ``inf``/``nan`` are written as Python's ``Infinity``/``NaN``, for files the
  package reads back and whose values must round-trip exactly (a training ``config.json``
  may hold an infinite option; a sweep chunk keeps ``min_clearance = inf`` without obstacles).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np

__all__ = [
    "NonFinite",
    "canonical_json",
    "current_umask",
    "dumps",
    "to_jsonable",
    "write_bytes_atomic",
    "write_json",
    "write_text_atomic",
]

NonFinite = Literal["null", "keep"]
_POLICIES = ("null", "keep")


def to_jsonable(
    obj: Any, *, nonfinite: NonFinite = "null", default: Callable[[Any], Any] | None = None
) -> Any:
    """``obj`` with plain JSON values only.

    Mappings become dicts with ``str`` keys; lists, tuples and numpy arrays become lists;
    numpy scalars become Python ``bool``/``int``/``float``/``str``; paths become ``str``;
    dataclass instances become dicts of their fields. Non-finite floats become ``None``
    under ``nonfinite="null"`` and stay under ``"keep"``. Any other object is passed to
    ``default`` (``None``: returned unchanged, so :func:`json.dumps` names its type).
    """
    if nonfinite not in _POLICIES:
        raise ValueError(f"nonfinite must be one of {_POLICIES}, got {nonfinite!r}")
    return _convert(obj, nonfinite, default)


def _convert(obj: Any, nonfinite: str, default: Callable[[Any], Any] | None) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _convert(v, nonfinite, default) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_convert(v, nonfinite, default) for v in obj]
    if isinstance(obj, np.ndarray):
        return _convert(obj.tolist(), nonfinite, default)
    if isinstance(obj, np.generic):
        return _convert(obj.item(), nonfinite, default)
    if isinstance(obj, bool | int | str) or obj is None:
        return obj
    if isinstance(obj, float):
        return None if nonfinite == "null" and not math.isfinite(obj) else float(obj)
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        fields = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
        return _convert(fields, nonfinite, default)
    return obj if default is None else _convert(default(obj), nonfinite, None)


def dumps(
    obj: Any,
    *,
    indent: int | None = None,
    nonfinite: NonFinite = "null",
    default: Callable[[Any], Any] | None = None,
) -> str:
    """JSON text of :func:`to_jsonable` ``(obj)``; strict JSON under ``nonfinite="null"``."""
    value = to_jsonable(obj, nonfinite=nonfinite, default=default)
    return json.dumps(value, indent=indent, allow_nan=nonfinite == "keep")


def write_json(
    path: str | os.PathLike[str],
    obj: Any,
    *,
    indent: int | None = None,
    nonfinite: NonFinite = "null",
    default: Callable[[Any], Any] | None = None,
    newline: bool = False,
) -> Path:
    """Write :func:`dumps` ``(obj)`` to ``path`` atomically (:func:`write_text_atomic`): a
    reader never sees a half-written file, and a failed write leaves an old file as it was."""
    text = dumps(obj, indent=indent, nonfinite=nonfinite, default=default)
    return write_text_atomic(path, text + "\n" if newline else text)


def canonical_json(obj: Any) -> str:
    """Compact key-sorted JSON of ``obj`` (other objects as ``str``): the text a digest of
    ``obj`` is taken over, equal for equal content whatever the key order."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def current_umask() -> int:
    """The process's file-mode creation mask (read without changing it)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to a temporary file beside ``path``, then rename it to ``path``."""
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to a temporary file beside ``path``, then rename it to ``path``: a
    reader never sees a half-written file, and a failed write leaves an old file as it was."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.partial-", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        # mkstemp makes the file 0600; give it the mode a plain open() would
        os.chmod(tmp, 0o666 & ~current_umask())
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return p
