"""The package's shape: cheap lazy imports, a numerical core without pycolmap, layers without
cycles, modules and functions of a readable size (docs/architecture.md)."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

import colmap_sdr

PACKAGE = Path(colmap_sdr.__file__).resolve().parent
# The numerical core: numpy, scipy and clarabel only.
CORE_PACKAGES = ("core", "motion", "locations")
# What each layer may import from the package (besides itself).
ALLOWED = {
    "core": set(),
    "motion": {"core"},
    "locations": {"core", "motion"},
    "colmap": {"core", "errors"},
    "evaluation": {"core", "motion"},
    "pipeline": {"core", "motion", "locations", "colmap", "evaluation", "errors", "version"},
    "cli": {"core", "motion", "locations", "colmap", "evaluation", "pipeline", "errors", "version"},
    "errors": set(),
    "version": set(),
    "__init__": {"version"},
}
HEAVY = ("pycolmap", "cv2", "dask", "distributed", "matplotlib", "tqdm", "threadpoolctl")
MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 80  # the whole def, its docstring included


def _modules_loaded_after(code: str) -> set[str]:
    """Top-level names in sys.modules after running ``code`` in a fresh interpreter."""
    script = f"import sys\n{code}\nimport json\nprint(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}})))"
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _package_modules() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def _top_level_imports(path: Path, *, every: bool = False) -> set[str]:
    """Package modules imported at module level (not inside functions or TYPE_CHECKING);
    ``every``: also those under TYPE_CHECKING and inside functions."""
    tree = ast.parse(path.read_text())
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()

    def add(node: ast.Import | ast.ImportFrom) -> None:
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("colmap_sdr"))
            return
        if node.level:
            base = package.split(".")
            base = base[: len(base) - node.level + 1]
            module = ".".join(base + ([node.module] if node.module else []))
        else:
            module = node.module or ""
        if not module.startswith("colmap_sdr"):
            return
        for alias in node.names:
            # "from . import x" may name a submodule
            candidate = f"{module}.{alias.name}"
            found.add(candidate if _exists(candidate) else module)

    def visit(nodes: list[ast.stmt]) -> None:
        for node in nodes:
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                continue
            if isinstance(node, (ast.If, ast.Try)):
                visit(node.body)
                visit(getattr(node, "orelse", []))
                for handler in getattr(node, "handlers", []):
                    visit(handler.body)
            elif isinstance(node, (ast.Import, ast.ImportFrom)):
                add(node)

    if every:
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                add(node)
    else:
        visit(tree.body)
    return found


def _exists(module: str) -> bool:
    relative = Path(*module.split(".")[1:])
    return (PACKAGE / relative).with_suffix(".py").is_file() or (PACKAGE / relative / "__init__.py").is_file()


def _layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def test_import_colmap_sdr_is_cheap():
    loaded = _modules_loaded_after("import colmap_sdr")
    assert not loaded & {*HEAVY, "numpy", "scipy", "clarabel"}, loaded & {*HEAVY, "numpy", "scipy", "clarabel"}


def test_the_numerical_core_never_loads_pycolmap():
    imports = "\n".join(
        f"import {_module_name(p)}"
        for p in _package_modules()
        if _layer(_module_name(p)) in CORE_PACKAGES
    )
    loaded = _modules_loaded_after(imports)
    assert "numpy" in loaded and "scipy" in loaded
    assert not loaded & set(HEAVY), f"the core loaded {sorted(loaded & set(HEAVY))}"


def test_every_public_name_resolves_lazily():
    for name in colmap_sdr.__all__:
        assert getattr(colmap_sdr, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nonexistent'"):
        colmap_sdr.nonexistent  # noqa: B018


def test_layers_import_only_the_layers_below():
    offences = []
    for path in _package_modules():
        module = _module_name(path)
        layer = _layer(module)
        for imported in _top_level_imports(path):
            target = _layer(imported)
            if target != layer and target not in ALLOWED[layer] and imported != "colmap_sdr":
                offences.append(f"{module} imports {imported}")
    assert not offences, offences


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` (module -> modules it imports), or None; a package's
    __init__ re-exporting its own submodules is not a cycle in execution order."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if nxt == node or nxt not in graph:
                continue
            if state.get(nxt) == 1:
                cycle = stack[stack.index(nxt):] + [nxt]
                if not all(n.startswith(cycle[0] + ".") or n == cycle[0] for n in cycle):
                    return cycle
            elif state.get(nxt) is None:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        state[node] = 2
        return None

    for module in sorted(graph):
        if module not in state:
            found = visit(module)
            if found:
                return found
    return None


def test_no_import_cycle():
    graph = {_module_name(p): _top_level_imports(p) for p in _package_modules()}
    cycle = _cycle(graph)
    assert cycle is None, " -> ".join(cycle)


def test_no_import_circle_through_types_or_deferred_imports():
    # Imports under TYPE_CHECKING and inside functions do not run at import time, but a
    # circle through them is still two modules that each need the other (issue 26). The
    # package root is left out: its lazy names point at every layer.
    graph = {_module_name(p): _top_level_imports(p, every=True) - {"colmap_sdr"}
             for p in _package_modules() if _module_name(p) != "colmap_sdr"}
    cycle = _cycle(graph)
    assert cycle is None, " -> ".join(cycle)


def test_modules_stay_readable():
    long = {
        _module_name(p): n
        for p in _package_modules()
        if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES
    }
    assert not long, long


def test_functions_stay_readable():
    long = {}
    for path in _package_modules():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if (n := node.end_lineno - node.lineno + 1) > MAX_FUNCTION_LINES:
                    long[f"{_module_name(path)}.{node.name}"] = n
    assert not long, long


def test_the_version_is_the_one_pyproject_names():
    import re

    text = (PACKAGE.parent / "pyproject.toml").read_text()
    assert re.search(r'^version = "([^"]+)"', text, re.M).group(1) == colmap_sdr.__version__


def test_a_png_written_after_pycolmap_loaded_does_not_crash(tmp_path):
    # pycolmap's extension exports its own zlib; imported first, Pillow's PNG encoder binds to
    # it and the process aborts (colmap_sdr/__init__.py loads Python's zlib first).
    code = (
        "from colmap_sdr.colmap import feature_options\n"
        "import numpy as np\n"
        "from colmap_sdr.evaluation.plots import plot_top_view\n"
        f"plot_top_view({str(tmp_path / 'top.png')!r}, np.random.default_rng(0).normal(size=(5, 3)),"
        " title='t')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "top.png").stat().st_size > 0
