"""A real install works (issue 12): the wheel, installed (not editable) into a fresh virtual environment, runs
``tvf maps list``, ``tvf plan``, ``tvf sim`` and a quick variant of every ``tvf bench`` suite from a directory
outside the checkout.

The fresh environment gets the third-party dependencies without downloading them again: a ``.pth`` file lists the
checkout venv's site-packages directory.  A plain path line in a ``.pth`` file only appends the directory to
``sys.path``; the ``.pth`` files inside it (among them the editable install's finder, which would map ``server``
etc. to the checkout) are not processed — the first test checks that every tvf package resolves inside the fresh
environment.  Building the wheel uses pip's usual isolated build (setuptools and wheel from the configured local
package index).  Loopback only: the e2e and fuzz suites start their router and services on free local ports.
"""
from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import sysconfig
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("maps", "controllers", "planner", "reproductions", "server")
TIMEOUT_S = 600  # per command: a hung command fails the test instead of the whole suite
# (output the suites print, so a failure shows what went wrong)


def _run(cmd, *, cwd, env, timeout=TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def _explain(p: subprocess.CompletedProcess) -> str:
    return f"exit {p.returncode}\n--- stdout\n{p.stdout[-3000:]}\n--- stderr\n{p.stderr[-3000:]}"


def _copy_source(dst: Path) -> Path:
    """The files a wheel is built from, without build/ or egg-info leftovers of the checkout (stale files in
    ``build/lib`` would end up in the wheel)."""
    src = dst / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, src / pkg, ignore=ignore)
    return src


def test_every_suite_has_a_quick_variant_it_accepts():
    """The registry: each suite of SUITES has a QUICK entry whose options its function takes (in the checkout)."""
    import inspect

    from server.commands.bench import QUICK, SUITES, load_suite

    assert set(QUICK) == set(SUITES)
    for name in SUITES:
        params = inspect.signature(load_suite(name)).parameters
        assert set(QUICK[name]) <= set(params), (name, set(QUICK[name]) - set(params))
        assert "progress" in params, name  # tvf bench reports every suite's progress


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(bin directory of the fresh venv, a work directory outside the checkout, environment for the commands)."""
    tmp = tmp_path_factory.mktemp("wheel")
    assert not tmp.resolve().is_relative_to(ROOT)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env.update(MPLBACKEND="Agg", TVF_PROGRESS="plain", PYTHONDONTWRITEBYTECODE="1")
    src = _copy_source(tmp)
    dist = tmp / "dist"
    p = _run([sys.executable, "-m", "pip", "wheel", src, "--no-deps", "-w", dist, "-q"], cwd=tmp, env=env)
    assert p.returncode == 0, _explain(p)
    wheels = sorted(dist.glob("tvf-*.whl"))
    assert len(wheels) == 1, wheels
    venv = tmp / "venv"
    p = _run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=tmp, env=env)
    assert p.returncode == 0, _explain(p)
    vpy = venv / "bin" / "python"
    p = _run([sys.executable, "-m", "pip", "--python", vpy, "install", "--no-deps", "--no-index", "-q", wheels[0]],
             cwd=tmp, env=env)
    assert p.returncode == 0, _explain(p)
    fresh_site = Path(_run([vpy, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                           cwd=tmp, env=env).stdout.strip())
    deps_site = Path(sysconfig.get_paths()["purelib"])  # this venv's: numpy, gtsam, zenoh ... (never tvf itself)
    assert deps_site in map(Path, site.getsitepackages()) and deps_site != fresh_site
    (fresh_site / "tvf_test_deps.pth").write_text(f"{deps_site}\n")
    work = tmp / "work"
    work.mkdir()
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    return venv / "bin", work, env, fresh_site


def test_the_wheel_is_what_runs(installed):
    """Every tvf package comes from the fresh venv's site-packages (not the checkout, not the editable finder);
    the timing scripts (bench/) and tests are not installed."""
    bindir, work, env, fresh_site = installed
    code = ("import json, importlib.util as u; import " + ", ".join(PACKAGES) + "; "
            "print(json.dumps({'files': {m: __import__(m).__file__ for m in " + repr(PACKAGES) + "}, "
            "'bench': u.find_spec('bench') is not None, 'tests': u.find_spec('tests') is not None, "
            "'numpy': __import__('numpy').__file__}))")
    p = _run([bindir / "python", "-c", code], cwd=work, env=env)
    assert p.returncode == 0, _explain(p)
    out = json.loads(p.stdout)
    for mod, f in out["files"].items():
        path = Path(f).resolve()
        assert path.is_relative_to(fresh_site.resolve()), (mod, f)
        assert not path.is_relative_to(ROOT), (mod, f)
    assert not out["bench"] and not out["tests"]
    assert not Path(out["numpy"]).resolve().is_relative_to(fresh_site.resolve())  # the dependency comes via the .pth
    assert (bindir / "tvf").is_file()
    data = fresh_site / "maps" / "data" / "scenarios" / "ch5_gp_case1.yaml"
    assert data.is_file()  # package data shipped


def test_maps_plan_sim(installed):
    bindir, work, env, _ = installed
    tvf = bindir / "tvf"
    p = _run([tvf, "maps", "list"], cwd=work, env=env)
    assert p.returncode == 0, _explain(p)
    assert "ch5_gp_case1" in p.stdout and "ch4_sim1" in p.stdout
    out = work / "plan.json"
    p = _run([tvf, "plan", "ch5_gp_case1", "--out", out], cwd=work, env=env)
    assert p.returncode == 0, _explain(p)
    doc = json.loads(out.read_text())
    assert doc["schema"] == "tvf.trajectory/1" and doc["agents"], sorted(doc)
    assert "ch5_gp_case1: SUCCEEDED" in p.stdout, p.stdout
    p = _run([tvf, "sim", "ch4_sim1", "--plot", work / "sim"], cwd=work, env=env)
    assert p.returncode == 0, _explain(p)
    assert "ch4_sim1" in p.stdout and "reached" in p.stdout
    assert any((work / "sim").glob("*.png"))


def test_every_bench_suite_quick(installed):
    """``tvf bench SUITE --quick`` for every registered suite: exit 0, rows JSON and Markdown written.  Two at a
    time (two cores; the e2e demo mostly waits on its team clock)."""
    from server.commands.bench import SUITES

    bindir, work, env, _ = installed
    tvf = bindir / "tvf"

    def one(suite):
        d = work / f"bench_{suite}"
        d.mkdir()
        return suite, d, _run([tvf, "bench", suite, "--quick", "--json", d / "rows.json", "--md", d / "table.md"],
                              cwd=d, env=env)

    order = ["e2e", "replan", "apf", "refine", "formation", "fuzz", "planner", "ch3"]  # longest first
    assert set(order) == set(SUITES), "a new suite: add it here (and its QUICK entry)"
    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(one, order))
    failed = [f"{s}: {_explain(p)}" for s, _, p in results if p.returncode != 0]
    assert not failed, "\n\n".join(failed)
    for suite, d, p in results:
        rows = json.loads((d / "rows.json").read_text())
        assert isinstance(rows, list) and rows, suite
        md = (d / "table.md").read_text()
        assert "|---|" in md, (suite, md[:300])  # a Markdown table
        assert f"{suite}: {len(rows)} rows" in p.stdout, (suite, p.stdout[-500:])
