"""Import structure: imports point one way (no cycles; spotter imports no orchestration) and the device
runtime imports with the pipeline stack (Prefect, Dask, osmnx, geopandas, pyarrow) blocked."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("spotter", "tasks", "flows", "catalog")  # folders; the last three install as spotter.<name>
ORCHESTRATION = ("spotter.tasks", "spotter.flows", "spotter.catalog")
BLOCKED = ("prefect", "prefect_dask", "dask", "distributed", "osmnx", "geopandas", "pyarrow")
DEVICE_RUNTIME = (
    "spotter.localize.engine",
    "spotter.localize.run",
    "spotter.localize.tilestore",
    "spotter.localize.output",
    "spotter.localize.sequence",
    "spotter.cli.localize",
    "spotter.tiles.bundle",
    "spotter.tiles.catalogdir",
    "spotter.tiles.devicestore",
    "spotter.tiles.sync",
    "spotter.tiles.store",
)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[0] != "spotter":
        parts = ["spotter", *parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    """Every module of the four packages, by dotted name."""
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _imported(name: str, path: Path, modules: dict[str, Path]) -> list[tuple[str, bool]]:
    """Every module `path` imports, with whether the import sits inside a function; at any depth, relative
    imports resolved, and `from a import b` naming module a.b when that is one of ours, else a."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: list[tuple[str, bool]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        if isinstance(node, ast.Import):
            out.extend((alias.name, in_function) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            for alias in node.names:
                full = f"{base}.{alias.name}"
                out.append((full if full in modules else base, in_function))
        inside = in_function or isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
        for child in ast.iter_child_nodes(node):
            visit(child, inside)

    visit(ast.parse(path.read_text(), str(path)), False)
    return out


def _graph() -> tuple[dict[str, set[str]], dict[str, list[tuple[str, bool]]]]:
    """Edges between our modules, and every import of each module (ours or not, with its in-function flag)."""
    modules = _modules()
    raw = {name: _imported(name, path, modules) for name, path in modules.items()}
    edges = {name: {m for m, _ in imports if m in modules and m != name} for name, imports in raw.items()}
    return edges, raw


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_the_graph_sees_function_level_and_relative_imports():
    edges, _ = _graph()
    assert "spotter.catalog.stac" in edges["spotter.catalog.folder"]  # imported inside Catalog.stac
    assert "spotter.registry" in edges["spotter.vision.features"]


def test_no_import_cycles():
    edges, _ = _graph()
    assert _cycles(edges) == []


def _bad(raw: dict[str, list[tuple[str, bool]]], importer: str, banned: tuple[str, ...], lazy_ok: bool) -> dict:
    """Imports of packages `banned` by modules under `importer` (those inside a function pass when `lazy_ok`)."""
    bad = {
        name: sorted(
            {
                m
                for m, in_function in imports
                if any(m == b or m.startswith(b + ".") for b in banned) and not (lazy_ok and in_function)
            }
        )
        for name, imports in raw.items()
        if name == importer or name.startswith(importer + ".")
    }
    return {k: v for k, v in bad.items() if v}


def test_spotter_imports_no_orchestration_package():
    """The library never imports tasks, flows or catalog; the CLI (the composition root) only inside the
    commands that orchestrate (build, refresh, bundle, bench, demo), never tasks."""
    _, raw = _graph()
    library = {
        k: v
        for k, v in _bad(raw, "spotter", ORCHESTRATION, lazy_ok=False).items()
        if not k.startswith(("spotter.cli", *(f"{pkg}." for pkg in ORCHESTRATION))) and k not in ORCHESTRATION
    }
    assert library == {}
    assert _bad(raw, "spotter.cli", ORCHESTRATION, lazy_ok=True) == {}
    assert _bad(raw, "spotter.cli", ("spotter.tasks",), lazy_ok=False) == {}


def test_tasks_import_no_flows():
    _, raw = _graph()
    assert _bad(raw, "spotter.tasks", ("spotter.flows",), lazy_ok=False) == {}


BLOCKER = """
import importlib, sys
BLOCKED = set(sys.argv[2].split(","))
class Blocker:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{name} is blocked: the device runtime must not import it")
sys.meta_path.insert(0, Blocker())
importlib.import_module(sys.argv[1])
"""


@pytest.mark.parametrize("module", DEVICE_RUNTIME)
def test_device_runtime_imports_with_the_pipeline_stack_blocked(module):
    res = subprocess.run(
        [sys.executable, "-c", BLOCKER, module, ",".join(BLOCKED)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert res.returncode == 0, res.stderr.strip().splitlines()[-1]
