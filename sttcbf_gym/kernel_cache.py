"""Keep numba's on-disk cache of this package consistent with the package's sources.

numba keys a cached function on the one source file that defines it (modification time and
size). A function compiled together with functions of *other* modules keeps its old
machine code when only those modules change: every plant entry in :mod:`sttcbf_gym.plants`
has the shield core compiled into it, the core calls the barrier and the tube evaluator,
and so on. After a ``git pull`` or an edit of an editable install it would silently run the
old shield. So the package keeps one stamp over all its compiled sources (the files that
use numba): when the stamp recorded beside the cache differs, :func:`refresh` removes every
cache file of the package before anything is loaded, and numba compiles once more.

Called by ``sttcbf_gym/__init__.py`` at import; hashing the sources takes about a
millisecond. A read-only install cannot hold a stamp; numba then caches in its user-wide
directory, which this module does not manage (a new install has new file times there).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

__all__ = ["STAMP_NAME", "refresh", "sources_digest"]

#: the stamp file, in the package's top-level ``__pycache__``
STAMP_NAME = "sttcbf-gym-kernels.sha256"
_PACKAGE = Path(__file__).resolve().parent


def sources_digest(package_dir: Path = _PACKAGE) -> str:
    """SHA-256 over the path and bytes of every ``.py`` file under ``package_dir`` that uses
    numba (the sources a cached kernel may contain)."""
    h = hashlib.sha256()
    for path in sorted(package_dir.rglob("*.py")):
        data = path.read_bytes()
        if b"numba" in data:
            h.update(path.relative_to(package_dir).as_posix().encode() + b"\0")
            h.update(data)
    return h.hexdigest()


def refresh(package_dir: Path = _PACKAGE) -> int:
    """Remove the package's numba cache files (``*.nbi``, ``*.nbc``) if the sources changed
    since they were written; returns how many were removed."""
    stamp = package_dir / "__pycache__" / STAMP_NAME
    digest = sources_digest(package_dir)
    try:
        if stamp.read_text() == digest:
            return 0
    except OSError:
        pass  # no stamp yet: the cache (if any) is of unknown sources
    removed = 0
    for pattern in ("*.nbi", "*.nbc"):
        for path in package_dir.rglob(f"__pycache__/{pattern}"):
            try:
                path.unlink()
                removed += 1
            except OSError:
                pass  # another process removed it first, or a read-only install
    try:
        stamp.parent.mkdir(exist_ok=True)
        tmp = stamp.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(digest)
        os.replace(tmp, stamp)  # atomic: concurrent imports never read half a stamp
    except OSError:
        pass  # read-only install: numba caches elsewhere (see the module docstring)
    return removed
