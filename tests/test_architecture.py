"""The tree is the architecture: the import graph of tracker/, read with ast.

Fails on an import cycle between tracker's modules, on a sink importing the loop, on a
sink or study reading RunResult from anywhere but the data module, and on filterpy,
rerun or mujoco imported outside their corners (DESIGN.md: only estimation imports
filterpy, only the rerun sink rerun, only the physics world and the video sink mujoco).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import tracker

PACKAGE = Path(tracker.__file__).resolve().parent
#: Contract aliases (tracker.scenario, .odometry, .world): they only re-bind a module.
ALIASES = {"tracker.scenario", "tracker.odometry", "tracker.world"}
LOOP = "tracker.core.runner"
CORNERS = {
    "filterpy": {"tracker.estimation.ekf", "tracker.estimation.invariant"},
    "numba": {"tracker.estimation.kernels", "tracker.estimation.smoother"},
    "rerun": {"tracker.sinks.rerun_sink"},
    "mujoco": {"tracker.worlds.physics", "tracker.sinks.render", "tracker.sinks.gl"},
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, name: str) -> set[str]:
    """Every module ``name`` imports (at any depth of the file, lazily or not)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")
                base = base[: len(base) - node.level + (1 if is_pkg else 0)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            # "from tracker.sinks import report" imports the module tracker.sinks.report
            out.update(f"{mod}.{a.name}" for a in node.names)
    return out


def _graph() -> dict[str, set[str]]:
    files = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in files.items():
        if name in ALIASES:
            continue
        graph[name] = {m for m in _imports(path, name)}
    return graph


GRAPH = _graph()


def _internal(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """The edges between tracker's own modules (a package's __init__ counts as itself)."""
    names = set(graph)
    return {n: {m for m in deps if m in names and m != n and not n.startswith(m + ".")}
            for n, deps in graph.items()}


def test_the_graph_sees_every_module_and_known_edges():
    assert {"tracker.core.runner", "tracker.core.run_data", "tracker.sinks.report",
            "tracker.estimation.ekf", "tracker.worlds.physics", "tracker.cli"} <= set(GRAPH)
    assert "tracker.core.run_data" in GRAPH["tracker.sinks.report"]
    assert "filterpy.kalman" in GRAPH["tracker.estimation.ekf"]


def test_no_import_cycle():
    graph = _internal(GRAPH)
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str):
        state[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                cycle = stack[stack.index(m):] + [m]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)


@pytest.mark.parametrize("name", sorted(n for n in GRAPH if n.startswith("tracker.sinks")))
def test_sinks_do_not_import_the_loop(name):
    assert LOOP not in GRAPH[name], f"{name} imports the loop ({LOOP}); read tracker.core.run_data"


@pytest.mark.parametrize("name", sorted(n for n in GRAPH
                                        if n.startswith(("tracker.sinks", "tracker.studies",
                                                         "tracker.campaigns"))))
def test_run_results_come_from_the_data_module(name):
    path = PACKAGE.parent.joinpath(*name.split(".")).with_suffix(".py")
    if not path.exists():
        path = path.with_suffix("") / "__init__.py"
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module == LOOP:
            pytest.fail(f"{name} imports {[a.name for a in node.names]} from the loop's module")


@pytest.mark.parametrize("library", sorted(CORNERS))
def test_heavy_libraries_stay_in_their_corners(library):
    users = sorted(n for n, deps in GRAPH.items()
                   if any(d == library or d.startswith(library + ".") for d in deps))
    assert set(users) <= CORNERS[library], (
        f"{library} imported outside {sorted(CORNERS[library])}: {sorted(set(users) - CORNERS[library])}")


def test_the_wheel_lists_every_package_and_maps_the_data_folders():
    """pyproject.toml names the packages one by one (the data folders are mapped in):
    a new subpackage missing from the list would be missing from the wheel."""
    import tomllib

    cfg = tomllib.loads((PACKAGE.parent / "pyproject.toml").read_text(encoding="utf-8"))
    st = cfg["tool"]["setuptools"]
    code = sorted(_module_name(p) for p in PACKAGE.rglob("__init__.py"))
    assert sorted(p for p in st["packages"] if not p.startswith("tracker.data.")) == code
    assert st["package-dir"] == {"tracker.data.models": "models",
                                 "tracker.data.scenarios": "scenarios"}
    for name, folder in st["package-dir"].items():
        pattern = st["package-data"][name][0]
        assert list((PACKAGE.parent / folder).glob(pattern)), f"{folder}/{pattern} is empty"
