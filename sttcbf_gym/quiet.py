"""Silencing C libraries that print to the process's standard streams (file descriptors 1, 2).

pybullet prints ``pybullet build time: ...`` to stderr when it is imported and ``argv[0]=``
to stdout on every connect, from C, straight to the file descriptors:
``contextlib.redirect_stdout`` cannot catch that, and the text corrupts JSON printed by the
scripts and clutters every notebook and log.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import tempfile
from collections.abc import Callable, Iterator

__all__ = ["drop_lines", "quiet_stdout"]

_STDOUT_FD = 1


def _flush_all() -> None:
    """Flush Python's and the C library's stdio buffers: on a pipe or file, C ``printf``
    output waits in them and would otherwise reach the descriptor after it is restored."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(AttributeError, OSError, ValueError):
            stream.flush()
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):  # no C runtime reachable so (e.g. Windows)
        pass


@contextlib.contextmanager
def _filtered(fd: int, keep: Callable[[bytes], bool]) -> Iterator[None]:
    """Collect what is written to ``fd`` during the block; afterwards write back the lines for
    which ``keep`` is true. The descriptor is restored however the block exits; if it is not
    open, the block runs unchanged."""
    _flush_all()
    try:
        saved = os.dup(fd)
    except OSError:  # the descriptor is closed: nothing can be printed anyway
        yield
        return
    try:
        with tempfile.TemporaryFile() as buf:
            os.dup2(buf.fileno(), fd)
            try:
                yield
            finally:
                _flush_all()
                os.dup2(saved, fd)
                buf.seek(0)
                kept = b"".join(line for line in buf.read().splitlines(True) if keep(line))
                if kept:
                    os.write(fd, kept)
    finally:
        os.close(saved)


def drop_lines(fd: int, *prefixes: str) -> contextlib.AbstractContextManager[None]:
    """During the block, drop the lines written to file descriptor ``fd`` that start with one
    of ``prefixes``; every other line is passed on (after the block, in order)."""
    pre = tuple(s.encode() for s in prefixes)
    return _filtered(fd, lambda line: not line.startswith(pre))


def quiet_stdout() -> contextlib.AbstractContextManager[None]:
    """Discard everything written to file descriptor 1 during the block (Python-level text
    printed before the block is flushed first and kept)."""
    return _filtered(_STDOUT_FD, lambda line: False)
