"""The package's numba cache follows its sources (``sttcbf_gym.kernel_cache``)."""

from __future__ import annotations

from pathlib import Path

from sttcbf_gym import kernel_cache


def _package(tmp_path: Path) -> Path:
    pkg = tmp_path / "pkg"
    (pkg / "sub" / "__pycache__").mkdir(parents=True)
    (pkg / "__pycache__").mkdir()
    (pkg / "core.py").write_text("from numba import njit\n")
    (pkg / "sub" / "entry.py").write_text("import numba\n")
    (pkg / "plain.py").write_text("x = 1\n")
    return pkg


def _cache_files(pkg: Path) -> list[Path]:
    for name in ("core.f-3.py312.nbi", "core.f-3.py312.1.nbc"):
        (pkg / "__pycache__" / name).write_bytes(b"old")
    (pkg / "sub" / "__pycache__" / "entry.g-9.py312.nbi").write_bytes(b"old")
    return sorted(pkg.rglob("*.nb[ic]"))


def test_cache_of_other_sources_is_removed_once(tmp_path: Path) -> None:
    pkg = _package(tmp_path)
    files = _cache_files(pkg)
    assert kernel_cache.refresh(pkg) == len(files) == 3  # no stamp: unknown sources
    assert not any(f.exists() for f in files)
    assert (pkg / "__pycache__" / kernel_cache.STAMP_NAME).read_text() == (
        kernel_cache.sources_digest(pkg)
    )
    files = _cache_files(pkg)
    assert kernel_cache.refresh(pkg) == 0  # same sources: the cache stays
    assert all(f.exists() for f in files)


def test_a_change_in_any_compiled_source_invalidates_every_cache_file(tmp_path: Path) -> None:
    pkg = _package(tmp_path)
    kernel_cache.refresh(pkg)
    files = _cache_files(pkg)
    (pkg / "plain.py").write_text("x = 2\n")  # no numba in it: not a kernel source
    assert kernel_cache.refresh(pkg) == 0
    # the callee's module changes; the caller's cache (another file) must go too
    (pkg / "sub" / "entry.py").write_text("import numba  # edited\n")
    assert kernel_cache.refresh(pkg) == 3
    assert not any(f.exists() for f in files)


def test_the_installed_package_has_a_current_stamp() -> None:
    pkg = Path(kernel_cache.__file__).resolve().parent
    stamp = pkg / "__pycache__" / kernel_cache.STAMP_NAME
    assert stamp.read_text() == kernel_cache.sources_digest()  # written at import
