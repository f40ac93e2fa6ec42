"""Golden test of the simulator: bundled scenarios run as ``tvf sim`` runs them, compared with a recording.

The recordings in ``tests/data/golden_sim_<case>.npz`` were made by the simulator before it was split
into a package (issue 12).  Every recorded array of the :class:`~controllers.simulate.SimResult` (every
agent's position, height, heading, velocity, command, local error, sliding variable, tilt, formation
error, target, saturation flag, offsets and height command at every control step) and its summary
(status, message, t_end, steps, reference_at_rest, metrics, events, the formation hook's report) must
match.

Tolerance 1e-9 (absolute, scaled by max(1, |value|)): on the machine that wrote the file the runs are
bit-identical (the test reports the largest difference it saw: 0 there), and a restructuring should keep
them so.  The closed loop amplifies one-ulp differences, and numpy picks its SIMD kernels for
exp/sin/hypot by CPU: on an AMD EPYC without AVX-512 (numpy's X86_V3 kernels) the cases differ from the
recordings by 8.7e-15 (ch4_sim1 TSMC), 4.2e-14 (SMC), 2.7e-13 (ch6_hetero) and 4.3e-12 (ch5_gap) (session
11; the tolerance was 1e-12 until then, which made the suite pass or fail by the host CI ran on).  A change of behaviour moves the recorded commands and
states by far more than 1e-9; one that does not is a change of floating-point operations, which the
reported difference still shows.  Regenerate (below) only when behaviour is meant to change.

Regenerate (only when behaviour is meant to change, and say so in the commit)::

    cd /work/main && .venv/bin/python tests/controllers/test_golden_sim.py --regenerate

The cases:

* ``ch4_sim1`` (one 2WMR, novel LiDAR APF, per-agent goal, stuck test) under TSMC and SMC (hand point);
* ``ch5_gap`` (four 2WMRs, supervised formation hook with LiDAR points, novel APF, walls);
* ``ch6_hetero`` (four 2WMRs and a quadrotor: ZOH plant, altitude PID and commanded heights, formation set).
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[1] / "data"
CASES = {  # name -> (scenario, controller)
    "ch4_sim1_tsmc": ("ch4_sim1", "tsmc"),
    "ch4_sim1_smc": ("ch4_sim1", "smc"),
    "ch5_gap_tsmc": ("ch5_gap", "tsmc"),
    "ch6_hetero_tsmc": ("ch6_hetero", "tsmc"),
}
ARRAYS = ("times", "positions", "z", "headings", "velocities", "commands", "local_errors", "sliding", "tilt",
          "formation_errors", "targets", "saturated", "offsets", "height_commands")
GOLDEN_SIM = 1e-9  # see the module docstring: bit-identical on one machine, 4.3e-12 measured on other numpy kernels


def golden_path(case: str) -> Path:
    return DATA / f"golden_sim_{case}.npz"


def build(scenario: str, controller: str):
    """The :class:`Simulation` ``tvf sim <scenario> --controller <controller>`` runs with its defaults
    (``--apf auto --avoid-variant lidar --formation auto``, no ``--seed``/``--set``/``--sim-set``);
    mirrors server/commands/sim.py's ``run``."""
    from controllers.apf import apf_from_scenario
    from controllers.formation_loop import formation_hook_from_scenario, wants_formation_hook
    from controllers.simulate import simulation_from_scenario
    from maps.scenario import load_scenario

    sc = load_scenario(scenario)
    has_obst = len(sc.world.primitives) > 0 or sc.world.grid is not None
    method = "novel" if has_obst and any(a.is_ground for a in sc.agents) else "none"
    fhook = None
    if wants_formation_hook(sc):
        assert not ("planner" in sc.parameters and sc.goals and not sc.formation_set), \
            f"{scenario}: tvf sim would plan the leaders (GPMP2); pick a supervised-formation scenario"
        fhook = formation_hook_from_scenario(sc, seed=0)
    hook = None if method == "none" else apf_from_scenario(sc, method, variant="lidar", overrides={})
    return simulation_from_scenario(sc, controller, seed=None, sim_overrides={}, controller_overrides={},
                                    avoidance=hook, formation=fhook)


def summary(res) -> dict:
    d = res.to_dict()
    d.pop("wall_time_s")
    return json.loads(json.dumps(d))  # tuples -> lists, as stored


def record(case: str) -> dict:
    scenario, controller = CASES[case]
    res = build(scenario, controller).run()
    out = {name: np.asarray(getattr(res, name)) for name in ARRAYS}
    out["summary_json"] = np.array(json.dumps(summary(res), sort_keys=True))
    return out


def _diff(a, b, path: str, worst: list) -> None:
    """Append (difference, path) pairs; raise AssertionError on a structural mismatch."""
    if isinstance(b, dict):
        assert isinstance(a, dict) and sorted(a) == sorted(b), f"{path}: keys {sorted(a)} != golden {sorted(b)}"
        for k in b:
            _diff(a[k], b[k], f"{path}.{k}", worst)
    elif isinstance(b, list):
        assert isinstance(a, list) and len(a) == len(b), f"{path}: length {len(a)} != golden {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            _diff(x, y, f"{path}[{i}]", worst)
    elif isinstance(b, float) and not isinstance(a, bool) and isinstance(a, (int, float)):
        if math.isfinite(b):
            worst.append((abs(a - b) / max(1.0, abs(b)), path))
        else:
            assert a == b or (math.isnan(a) and math.isnan(b)), f"{path}: {a} != golden {b}"
    else:
        assert a == b, f"{path}: {a!r} != golden {b!r}"


@pytest.mark.parametrize("case", sorted(CASES))
def test_simulator_matches_golden_recording(case):
    path = golden_path(case)
    if not path.exists():
        pytest.fail(f"golden file {path} is missing: regenerate it with "
                    f"`.venv/bin/python tests/controllers/test_golden_sim.py --regenerate` (from the tree whose "
                    f"behaviour is the reference) and commit it")
    with np.load(path, allow_pickle=False) as f:
        gold = {k: f[k] for k in f.files}
    got = record(case)
    assert sorted(got) == sorted(gold), f"{case}: recorded fields {sorted(got)} != golden {sorted(gold)}"
    worst = [(0.0, "")]
    gs = json.loads(str(gold["summary_json"]))
    _diff(json.loads(str(got["summary_json"])), gs, "summary", worst)
    assert gs["steps"] > 1000, "the golden run must exercise the loop"
    for name in ARRAYS:
        a, b = got[name], gold[name]
        assert a.shape == b.shape and a.dtype == b.dtype, \
            f"{case}.{name}: shape/dtype {a.shape} {a.dtype} != golden {b.shape} {b.dtype}"
        if b.dtype == bool:
            assert np.array_equal(a, b), f"{case}.{name}: {int((a != b).sum())} flags differ"
            continue
        assert np.array_equal(np.isfinite(a), np.isfinite(b)), f"{case}.{name}: non-finite entries differ"
        fin = np.isfinite(b)
        if fin.any():
            rel = np.abs(a[fin] - b[fin]) / np.maximum(1.0, np.abs(b[fin]))
            worst.append((float(rel.max()), name))
    d, where = max(worst)
    print(f"{case}: largest scaled difference {d:.3g}" + (f" ({where})" if d > 0 else " (bit-identical)"))
    assert d <= GOLDEN_SIM, f"{case}: {where} differs from the golden recording by {d:.3g} > {GOLDEN_SIM}"


def regenerate() -> None:
    DATA.mkdir(parents=True, exist_ok=True)
    for case in sorted(CASES):
        rec = record(case)
        np.savez_compressed(golden_path(case), **rec)
        s = json.loads(str(rec["summary_json"]))
        print(f"{golden_path(case)}: {s['status']} at t = {s['t_end']:.2f} s, {s['steps']} steps")


if __name__ == "__main__":
    if sys.argv[1:] != ["--regenerate"]:
        sys.exit("usage: python tests/controllers/test_golden_sim.py --regenerate")
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    regenerate()
