"""The package's plan, checked on its source: imports flow downward, no module uses another's
private names, functions stay short.

The checks read the code with :mod:`ast` (nothing is imported), so they see every module,
including those whose optional dependencies are missing; each helper is also run on a planted
package, so that a check that cannot fail would show. One test executes ``barrier.py`` on its
own, outside the package, to see that it needs no other module of it at run time.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "sttcbf_gym"

#: the math core (spec -> tube -> barrier -> qp -> shield core); those that exist are checked
MATH_CORE = (
    "spec",
    "tube",
    "tube_eval",
    "barrier",
    "qp",
    "shield_core",
    "plant",
    "viability",
)
#: what the math core must not import: Gymnasium, RL libraries and the layers above it
ABOVE_THE_CORE = (
    "gymnasium",
    "stable_baselines3",
    "torch",
    f"{PACKAGE}.envs",
    f"{PACKAGE}.shields",
    f"{PACKAGE}.training",
    f"{PACKAGE}.evaluation",
    f"{PACKAGE}.sweep",
)
#: what an environment module must not import: the shields and the RL layers that use envs
ABOVE_THE_ENVS = (
    f"{PACKAGE}.shields",
    f"{PACKAGE}.training",
    f"{PACKAGE}.evaluation",
    f"{PACKAGE}.sweep",
)


# ------------------------------------------------------------------------------------------
# the import graph
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Import:
    target: str  # the imported module (a submodule when ``from pkg import submodule``)
    line: int


def package_modules(root: Path, package: str = PACKAGE) -> dict[str, Path]:
    """Dotted name -> file of every module of ``package`` under ``root``."""
    mods = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        mods[".".join(parts)] = path
    return mods


def _is_type_checking(test: ast.expr) -> bool:
    if isinstance(test, ast.Name):
        return test.id == "TYPE_CHECKING"
    return isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"


def _runtime_nodes(node: ast.AST) -> Iterator[ast.AST]:
    """Every node below ``node`` except the bodies of ``if TYPE_CHECKING:`` (their ``else``
    runs). Imports inside functions count: they run when the function does."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.If) and _is_type_checking(child.test):
            for other in child.orelse:
                yield other
                yield from _runtime_nodes(other)
            continue
        yield child
        yield from _runtime_nodes(child)


def runtime_imports(name: str, path: Path, modules: Iterable[str]) -> list[Import]:
    """The modules that module ``name`` (file ``path``) imports when it runs."""
    known = set(modules)
    is_package = path.name == "__init__.py"
    out = []
    for node in _runtime_nodes(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [Import(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")[: None if is_package else -1]
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join([*base, *([node.module] if node.module else [])])
            else:
                mod = node.module or ""
            for alias in node.names:
                sub = f"{mod}.{alias.name}"
                out.append(Import(sub if sub in known else mod, node.lineno))
    return out


def import_graph(root: Path, package: str = PACKAGE) -> dict[str, dict[str, int]]:
    """module -> {module of the package it imports: first line}. Importing ``a.b`` also runs
    ``a/__init__``; that implied edge is left out (every module would point at the root)."""
    mods = package_modules(root, package)
    graph: dict[str, dict[str, int]] = {}
    for name, path in mods.items():
        edges: dict[str, int] = {}
        for imp in runtime_imports(name, path, mods):
            if imp.target in mods and imp.target != name:
                edges.setdefault(imp.target, imp.line)
        graph[name] = edges
    return graph


def find_cycle(graph: dict[str, dict[str, int]]) -> list[str] | None:
    """One import cycle as ``[a, b, ..., a]``, or ``None`` (depth-first search)."""
    state: dict[str, int] = {}  # 1 on the current path, 2 done
    path: list[str] = []

    def visit(v: str) -> list[str] | None:
        state[v] = 1
        path.append(v)
        for w in sorted(graph.get(v, {})):
            if state.get(w) == 1:
                return [*path[path.index(w) :], w]
            if w not in state and (cycle := visit(w)) is not None:
                return cycle
        path.pop()
        state[v] = 2
        return None

    for v in sorted(graph):
        if v not in state and (cycle := visit(v)) is not None:
            return cycle
    return None


def _under(module: str, prefixes: Iterable[str]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def forbidden_imports(
    root: Path, importers: Iterable[str], forbidden: Iterable[str], package: str = PACKAGE
) -> list[str]:
    """``"a imports b (line n)"`` for every runtime import of a module under ``importers``
    of a module under ``forbidden`` (third-party names included)."""
    mods = package_modules(root, package)
    found = []
    for name, path in mods.items():
        if not _under(name, importers):
            continue
        for imp in runtime_imports(name, path, mods):
            if _under(imp.target, forbidden):
                found.append(f"{name} imports {imp.target} (line {imp.line})")
    return found


def test_import_graph_has_no_cycle_or_upward_import() -> None:
    graph = import_graph(REPO_ROOT)
    assert len(graph) > 30, sorted(graph)  # the whole package was read
    # (a) no cycle, lazy imports inside functions included
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])
    # (b) the environments know nothing of the shields or of the RL layers above them
    upward = forbidden_imports(REPO_ROOT, [f"{PACKAGE}.envs"], ABOVE_THE_ENVS)
    assert not upward, upward
    # (c) the math core knows nothing of Gymnasium, the envs, the shields or training
    core = [f"{PACKAGE}.{m}" for m in MATH_CORE if f"{PACKAGE}.{m}" in graph]
    assert {f"{PACKAGE}.barrier", f"{PACKAGE}.tube", f"{PACKAGE}.spec"} <= set(core)
    upward = forbidden_imports(REPO_ROOT, core, ABOVE_THE_CORE)
    assert not upward, upward
    # the barrier sits below the tube: it names Tube only for type checking
    assert f"{PACKAGE}.tube" not in graph[f"{PACKAGE}.barrier"]


def test_barrier_module_runs_without_the_rest_of_the_package(tmp_path: Path) -> None:
    """barrier.py executed on its own, outside the package, needs no module of it but the
    tube evaluator below it (a bare package stub keeps the package's __init__ from running).
    Should it call one of its compiled functions, that compiles into a cache of its own: the
    package's cache would name the module it was compiled in and import it, and this
    module's entries must not enter the package's cache."""
    code = (
        "import importlib.util, sys, types\n"
        f"pkg = sys.modules[{PACKAGE!r}] = types.ModuleType({PACKAGE!r})\n"
        f"pkg.__path__ = [{str(REPO_ROOT / PACKAGE)!r}]\n"
        f"spec = importlib.util.spec_from_file_location('barrier_alone', {str(REPO_ROOT / PACKAGE / 'barrier.py')!r})\n"  # noqa: E501
        "mod = sys.modules['barrier_alone'] = importlib.util.module_from_spec(spec)\n"
        "spec.loader.exec_module(mod)\n"
        "assert mod.phi_prime_sup(2.0) > 1.0 and mod.initial_radius(2.0, 2.0, 2) > 0.0\n"
        f"print(sorted(m for m in sys.modules if m.split('.')[0] == {PACKAGE!r}))\n"
    )
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"[{PACKAGE!r}, '{PACKAGE}.tube_eval']"


#: modules that still use another module's private names, each with the reason
PRIVATE_NAMES_ALLOWED: dict[str, str] = {}


def _is_private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def private_names_used(root: Path, package: str = PACKAGE) -> list[str]:
    """``"a uses b._x (line n)"`` for every private name of another module of the package
    that a module imports (``from b import _x``) or reads (``b._x`` on an imported module
    ``b``). A package's own private submodules (``from pkg import _kernels`` inside ``pkg``)
    are its business and not reported."""
    mods = package_modules(root, package)
    found = []
    for name, path in mods.items():
        own_package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        bound: dict[str, str] = {}  # local name -> module of the package it is bound to
        for node in _runtime_nodes(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name in mods:
                        bound[alias.asname or alias.name] = alias.name
            elif isinstance(node, ast.ImportFrom) and node.module in mods:
                for alias in node.names:
                    sub = f"{node.module}.{alias.name}"
                    if sub in mods:
                        bound[alias.asname or alias.name] = sub
                    if _is_private(alias.name) and not (sub in mods and node.module == own_package):
                        found.append(f"{name} uses {node.module}.{alias.name} (line {node.lineno})")
            elif (
                isinstance(node, ast.Attribute)
                and _is_private(node.attr)
                and isinstance(node.value, ast.Name)
                and bound.get(node.value.id, name) != name
            ):
                target = bound[node.value.id]
                found.append(f"{name} uses {target}.{node.attr} (line {node.lineno})")
    return found


def test_no_private_names_across_modules() -> None:
    used = private_names_used(REPO_ROOT)
    allowed = [u for u in used if u.split()[0] in PRIVATE_NAMES_ALLOWED]
    assert not sorted(set(used) - set(allowed)), sorted(set(used) - set(allowed))
    stale = sorted(set(PRIVATE_NAMES_ALLOWED) - {u.split()[0] for u in allowed})
    if stale:
        warnings.warn(f"PRIVATE_NAMES_ALLOWED entries no longer needed: {stale}", stacklevel=1)


def _write_package(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)


def test_the_graph_checks_can_fail(tmp_path: Path) -> None:
    """The helpers above find a planted cycle and upward import, and skip TYPE_CHECKING."""
    _write_package(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/a.py": "from pkg import b\n",
            "pkg/b.py": "def f():\n    from . import c\n",
            "pkg/c.py": "import pkg.a\n",
            "pkg/d.py": (
                "from typing import TYPE_CHECKING\n"
                "if TYPE_CHECKING:\n    from pkg import e\nelse:\n    import json\n"
            ),
            "pkg/e.py": "from pkg.d import x\nimport gymnasium\n",
            "pkg/envs/__init__.py": "",
            "pkg/envs/m.py": "from ..shields.s import S\n",
            "pkg/shields/__init__.py": "",
            "pkg/shields/s.py": "S = 1\n",
        },
    )
    graph = import_graph(tmp_path, "pkg")
    assert graph["pkg.a"] == {"pkg.b": 1} and graph["pkg.b"] == {"pkg.c": 2}
    assert graph["pkg.d"] == {}  # the TYPE_CHECKING import is not a runtime edge
    assert graph["pkg.envs.m"] == {"pkg.shields.s": 1}  # relative import resolved
    assert find_cycle(graph) == ["pkg.a", "pkg.b", "pkg.c", "pkg.a"]
    del graph["pkg.c"]
    assert find_cycle(graph) is None
    found = forbidden_imports(tmp_path, ["pkg.envs"], ["pkg.shields"], "pkg")
    assert found == ["pkg.envs.m imports pkg.shields.s (line 1)"]
    found = forbidden_imports(tmp_path, ["pkg.e", "pkg.d"], ["gymnasium", "json"], "pkg")
    assert found == ["pkg.d imports json (line 5)", "pkg.e imports gymnasium (line 2)"]


def test_the_private_name_check_can_fail(tmp_path: Path) -> None:
    _write_package(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/a.py": "_X = 1\n",
            "pkg/b.py": "from pkg.a import _X\nfrom pkg import a as mod\nprint(mod._X)\n",
            "pkg/sub/__init__.py": "from pkg.sub import _kernels\n",
            "pkg/sub/_kernels.py": "",
            "pkg/sub/user.py": "from pkg.sub import _kernels\nfrom pkg.a import X\n",
        },
    )
    assert private_names_used(tmp_path, "pkg") == [
        "pkg.b uses pkg.a._X (line 1)",
        "pkg.b uses pkg.a._X (line 3)",
    ]


# ------------------------------------------------------------------------------------------
# function length
# ------------------------------------------------------------------------------------------
#: longest library function, in lines from its ``def`` to its last line (docstring included)
MAX_LINES = 80
#: longest numba-compiled function (``@njit`` / ``@jit``): a kernel split into named steps
MAX_LINES_COMPILED = 150
#: files (or folders, ending in "/") not checked yet, each with the reason; shrink it as
#: they are rewritten (test_no_long_functions warns about entries with nothing too long)
LONG_FUNCTIONS_ALLOWED = {
    "sttcbf_gym/qp.py": "rewritten in the shield-core redesign",
    "sttcbf_gym/envs/multi_uav.py": "rewritten in the shield-core redesign",
    "sttcbf_gym/envs/uav_model.py": "rewritten in the shield-core redesign",
}


def _allowed_by(rel: str) -> str | None:
    for entry in LONG_FUNCTIONS_ALLOWED:
        if rel == entry or (entry.endswith("/") and rel.startswith(entry)):
            return entry
    return None


def _is_compiled(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    for dec in fn.decorator_list:
        target = dec.func if isinstance(dec, ast.Call) else dec
        name = target.attr if isinstance(target, ast.Attribute) else getattr(target, "id", "")
        if name in ("njit", "jit"):
            return True
    return False


def long_functions(source: str, filename: str = "<source>") -> list[str]:
    """``"file:line name (n lines > limit)"`` for every function of ``source`` (methods and
    nested functions included) longer than its limit."""
    found = []
    for node in ast.walk(ast.parse(source, filename=filename)):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            assert node.end_lineno is not None
            n = node.end_lineno - node.lineno + 1
            limit = MAX_LINES_COMPILED if _is_compiled(node) else MAX_LINES
            if n > limit:
                found.append(f"{filename}:{node.lineno} {node.name} ({n} lines > {limit})")
    return found


def test_no_long_functions() -> None:
    files = sorted((REPO_ROOT / PACKAGE).rglob("*.py"))
    assert len(files) > 30
    too_long, still_needed = [], set()
    for path in files:
        rel = path.relative_to(REPO_ROOT).as_posix()
        found = long_functions(path.read_text(), rel)
        entry = _allowed_by(rel)
        if entry is None:
            too_long += found
        elif found:
            still_needed.add(entry)
    assert not too_long, "split these into named steps:\n" + "\n".join(too_long)
    stale = sorted(set(LONG_FUNCTIONS_ALLOWED) - still_needed)
    if stale:
        warnings.warn(
            f"LONG_FUNCTIONS_ALLOWED entries with no function too long (remove them): {stale}",
            stacklevel=1,
        )


def test_the_length_check_can_fail() -> None:
    body = "".join(f"    x{i} = {i}\n" for i in range(MAX_LINES - 1))
    assert long_functions(f"def ok():\n{body}") == []
    assert long_functions(f"def f():\n{body}    return 0\n") == [
        f"<source>:1 f ({MAX_LINES + 1} lines > {MAX_LINES})"
    ]
    inner = "".join("        " + line + "\n" for line in body.splitlines())
    nested = f"class C:\n    def m(self):\n        def g():\n{inner}            return 0\n"
    assert [s.split()[1] for s in long_functions(nested)] == ["m", "g"]
    kernel = "".join(f"    x{i} = {i}\n" for i in range(MAX_LINES_COMPILED - 1))
    assert long_functions(f"@njit\ndef k():\n{kernel}") == []  # 150 lines: a kernel may
    assert long_functions(f"@numba.njit(cache=True)\ndef k():\n{kernel}    return 0\n") != []
    assert long_functions(f"@functools.cache\ndef k():\n{kernel}") != []  # not compiled
