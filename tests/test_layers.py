"""DESIGN.md §1: imports point down only (AST scan of every module)."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
THIRD_PARTY_ALLOWED = {
    "maps": {"numpy", "scipy", "yaml"},
    "controllers": {"numpy", "scipy", "maps"},
    # skimage: the compiled minimum-cost-path search of planner.route (see BENCHMARKS.md, "Route search")
    "planner": {"numpy", "scipy", "gtsam", "casadi", "qpsolvers", "osqp", "skimage", "maps"},
}
PROJECT = {"maps", "controllers", "planner", "server"}
STDLIB_OK = set(__import__("sys").stdlib_module_names)


def _imports(path: Path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name.split(".")[0], node
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module.split(".")[0], node


@pytest.mark.parametrize("pkg", sorted(THIRD_PARTY_ALLOWED))
def test_package_imports_only_allowed_layers(pkg):
    bad = []
    for f in sorted((ROOT / pkg).rglob("*.py")):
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
    assert any((ROOT / "maps").rglob("*.py"))


@pytest.mark.parametrize("pkg", sorted(PROJECT))
def test_installed_packages_never_import_bench_or_tests(pkg):
    """bench/ and tests/ are not in the wheel: an installed tvf importing them fails (e.g. `tvf bench refine`)."""
    bad = [f"{f.relative_to(ROOT)}:{node.lineno} imports {top}"
           for f in sorted((ROOT / pkg).rglob("*.py")) for top, node in _imports(f) if top in ("bench", "tests")]
    assert not bad, "imports of unpackaged code:\n" + "\n".join(bad)
