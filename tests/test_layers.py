"""DESIGN.md §1: imports point down only (AST scan of every module of every installed package).

maps → controllers / planner (never each other) → reproductions (the ``tvf bench`` suites: maps, controllers,
planner, never the service) → server (everything installed).  ``bench/`` (timing scripts) and ``tests/`` are not
in the wheel: no installed module may import them (an installed ``tvf bench refine`` once ended in
``ModuleNotFoundError: bench``).
"""
import ast
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DECLARED = {  # import names of pyproject's dependencies and extras (the only third-party code a wheel may use)
    "numpy", "scipy", "gtsam", "casadi", "osqp", "qpsolvers", "zenoh", "yaml", "matplotlib", "skimage", "tqdm",
    "rosbags", "xxhash",  # extra ros2
    "ompl",  # extra bench (optional: tvf bench planner reports it missing)
}
THIRD_PARTY_ALLOWED = {
    "maps": {"numpy", "scipy", "yaml"},
    "controllers": {"numpy", "scipy", "maps"},
    # skimage: the compiled minimum-cost-path search of planner.route (see BENCHMARKS.md, "Route search")
    "planner": {"numpy", "scipy", "gtsam", "casadi", "qpsolvers", "osqp", "skimage", "maps"},
    # the reproductions behind `tvf bench`: the core packages, figures (lazily, inside functions), the optional
    # OMPL baseline; what they need of the service (planner composition, progress bars) is passed in
    "reproductions": {"numpy", "scipy", "yaml", "matplotlib", "ompl", "maps", "controllers", "planner"},
    # the service layer composes everything installed
    "server": DECLARED | {"maps", "controllers", "planner", "reproductions"},
}
PROJECT = set(THIRD_PARTY_ALLOWED)
"""Every installed top-level package (tests below check this is pyproject's list)."""
LAZY_PLOTTING = {"reproductions", "server"}
"""Packages that may import matplotlib outside a plots.py module, but only inside a function."""
STDLIB_OK = set(sys.stdlib_module_names)


def _imports(path: Path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name.split(".")[0], node
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module.split(".")[0], node


def _module_level_imports(path: Path):
    """Imports executed when the module is imported (not inside a function body)."""
    def walk(node):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                continue
            if isinstance(child, ast.Import):
                for a in child.names:
                    yield a.name.split(".")[0], child
            elif isinstance(child, ast.ImportFrom) and child.level == 0 and child.module:
                yield child.module.split(".")[0], child
            yield from walk(child)

    yield from walk(ast.parse(path.read_text()))


def _files(pkg: str):
    return sorted((ROOT / pkg).rglob("*.py"))


@pytest.mark.parametrize("pkg", sorted(THIRD_PARTY_ALLOWED))
def test_package_imports_only_allowed_layers(pkg):
    bad = []
    for f in _files(pkg):
        plotting = f.name.endswith("plots.py")
        for top, node in _imports(f):
            if top in STDLIB_OK or top == pkg:
                continue
            if plotting and top == "matplotlib":
                continue
            if top not in THIRD_PARTY_ALLOWED[pkg]:
                bad.append(f"{f.relative_to(ROOT)}:{node.lineno} imports {top}")
    assert not bad, "layer violations:\n" + "\n".join(bad)


def test_scan_sees_files():
    for pkg in PROJECT:
        assert any((ROOT / pkg).rglob("*.py")), pkg
    assert (ROOT / "reproductions" / "ch3.py").is_file() and (ROOT / "server" / "cli.py").is_file()


def test_every_installed_package_is_checked():
    """pyproject's package list is exactly the scanned one: a new top-level package cannot escape the checks."""
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())
    include = conf["tool"]["setuptools"]["packages"]["find"]["include"]
    assert {p.rstrip("*") for p in include} == PROJECT


@pytest.mark.parametrize("pkg", sorted(PROJECT))
def test_installed_packages_never_import_bench_or_tests(pkg):
    """bench/ and tests/ are not in the wheel: an installed tvf importing them fails (e.g. `tvf bench refine`)."""
    bad = [f"{f.relative_to(ROOT)}:{node.lineno} imports {top}"
           for f in _files(pkg) for top, node in _imports(f) if top in ("bench", "tests")]
    assert not bad, "imports of unpackaged code:\n" + "\n".join(bad)


def test_reproductions_never_import_the_service_layer():
    """Said twice on purpose (the table above allows it too): the suites take the service's planner and progress
    bars as parameters instead."""
    bad = [f"{f.relative_to(ROOT)}:{node.lineno} imports {top}"
           for f in _files("reproductions") for top, node in _imports(f) if top in ("server", "bench")]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("pkg", sorted(LAZY_PLOTTING))
def test_matplotlib_only_inside_functions(pkg):
    """Importing a suite or a command must not load matplotlib (CONTRIBUTING: plotting imported lazily)."""
    bad = [f"{f.relative_to(ROOT)}:{node.lineno} imports matplotlib at module level"
           for f in _files(pkg) for top, node in _module_level_imports(f) if top == "matplotlib"]
    assert not bad, "\n".join(bad)


def test_scanner_catches_violations(tmp_path):
    """The AST scan sees nested, aliased and module-level imports (a check that could never fail proves nothing)."""
    f = tmp_path / "m.py"
    f.write_text("import os\nfrom server.planning import plan_scenario\n"
                 "def g():\n    import bench.timing as t\n    import matplotlib\n")
    assert {t for t, _ in _imports(f)} == {"os", "server", "bench", "matplotlib"}
    assert {t for t, _ in _module_level_imports(f)} == {"os", "server"}
