"""Continuously variable formation (SPEC §6, (6.1)–(6.3))."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers.errors import ControllerValueError
from controllers.formation import (FormationParams, FormationSet, VariableFormation, blend_offsets, height_from_zeta,
                                   line, progress_from_width, square, triangle, zeta_from_width)
from controllers.formation.shapes import formation_from_scenario
from maps.scenario import load_scenario
from tests.tolerances import EXACT

M2 = (1.5, 0.5)
M3 = (3.0, 2.0, 0.8)


def test_zeta_check_value_of_spec():
    i, z, imp = zeta_from_width(0.8, M2)
    assert (i, imp) == (0, False)
    assert z == pytest.approx(0.3, abs=EXACT)  # 70 % of the way to the narrow formation


def test_width_within_float_noise_of_m_i_snaps_to_it():
    assert zeta_from_width(0.5 - 1e-15, M2) == (0, 0.0, False)
    assert zeta_from_width(1.5 - 1e-15, M2) == (0, 1.0, False)
    assert zeta_from_width(0.5 - 1e-6, M2)[2]


def test_zeta_segments_and_ends():
    assert zeta_from_width(2.0, M2) == (0, 1.0, False)
    assert zeta_from_width(math.inf, M2) == (0, 1.0, False)
    assert zeta_from_width(1.5, M2) == (0, 1.0, False)
    assert zeta_from_width(0.5, M2)[1:] == (0.0, False)
    assert zeta_from_width(0.3, M2) == (0, 0.0, True)
    assert zeta_from_width(2.5, M3)[:2] == (0, pytest.approx(0.5))
    assert zeta_from_width(1.4, M3)[:2] == (1, pytest.approx(0.5))
    i, z, imp = zeta_from_width(np.array([4.0, 2.5, 2.0, 1.4, 0.8, 0.1]), M3)
    # W = M_2 = 2.0 lies on segment 0 (M_2 <= W < M_1) with ζ = 0: the same offsets as segment 1 with ζ = 1
    assert i.tolist() == [0, 0, 0, 1, 1, 1] and imp.tolist() == [False] * 5 + [True]
    assert np.allclose(z, [1, 0.5, 0, 0.5, 0, 0])


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(0.1, 5.0), min_size=2, max_size=5, unique=True), st.floats(0, 8), st.floats(0, 8))
def test_zeta_is_clipped_and_progress_continuous_and_monotone(ms, w1, w2):
    M = np.sort(np.array(ms))[::-1]
    if np.min(-np.diff(M)) < 1e-3:
        return
    for w in (w1, w2):
        i, z, imp = zeta_from_width(w, M)
        assert 0.0 <= z <= 1.0 and 0 <= i <= len(M) - 2
        assert imp == (w < M[-1] * (1 - 1e-9))  # widths within float noise of M_n snap to it
        if w >= M[0]:
            assert (i, z) == (0, 1.0)
        if w < M[-1]:
            assert (i, z) == (len(M) - 2, 0.0)
    t1, _ = progress_from_width(w1, M)
    t2, _ = progress_from_width(w2, M)
    assert 0.0 <= t1 <= len(M) - 1
    # continuous (Lipschitz with the steepest segment) and non-increasing in W
    assert abs(t1 - t2) <= abs(w1 - w2) / np.min(-np.diff(M)) + 1e-12
    if w1 <= w2:
        assert t1 >= t2 - 1e-12


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 3.0), st.floats(1e-6, 1e-3))
def test_offsets_are_continuous_in_width(w, dw):
    fs = FormationSet(shapes=(triangle(1.6), line(3, 0.6)), min_widths=(2.0, 0.6))
    a = blend_offsets(fs.stack, progress_from_width(w, fs.min_widths)[0])
    b = blend_offsets(fs.stack, progress_from_width(w + dw, fs.min_widths)[0])
    span = np.abs(fs.stack[0] - fs.stack[1]).max()
    assert np.abs(a - b).max() <= span * dw / (2.0 - 0.6) + 1e-12


def test_blend_is_6_2_6_3():
    fs = FormationSet(shapes=(square(1.0), line(4, 0.5)), min_widths=M2)
    vf = VariableFormation(fs, FormationParams(zeta_rate=math.inf))
    cmd = vf.update(0.8, 0.1)
    assert cmd.zeta == pytest.approx(0.3) and cmd.index == 0
    assert np.allclose(cmd.offsets, 0.3 * fs.shapes[0].offsets + 0.7 * fs.shapes[1].offsets, atol=EXACT)
    assert vf.update(math.inf, 0.1).offsets == pytest.approx(fs.shapes[0].offsets)
    cmd = vf.update(0.2, 0.1)
    assert cmd.impassable and np.allclose(cmd.offsets, fs.shapes[1].offsets)


def test_transition_is_rate_limited_both_ways():
    fs = FormationSet(shapes=(square(1.0), line(4, 0.5)), min_widths=M2)
    prm = FormationParams(zeta_rate=0.2)
    vf = VariableFormation(fs, prm)
    dt = 0.05
    taus = []
    for W in [0.5] * 150 + [math.inf] * 150:
        cmd = vf.update(W, dt)
        taus.append(cmd.progress)
    taus = np.array(taus)
    assert np.all(np.abs(np.diff(np.concatenate([[0.0], taus]))) <= prm.zeta_rate * dt + 1e-12)
    assert taus[:100].max() == pytest.approx(1.0)  # reaches the line after 1/0.2 = 5 s (100 steps)
    assert taus[99] == pytest.approx(1.0) and taus[98] < 1.0
    assert taus[-1] == pytest.approx(0.0) and cmd.settled
    with pytest.raises(ControllerValueError, match="dt"):
        vf.update(1.0, -0.1)
    with pytest.raises(ControllerValueError, match="W"):
        vf.update(float("nan"), 0.1)


def test_quadrotor_height_follows_zeta_in_ch6_hetero():
    sc = load_scenario("ch6_hetero")
    ids, _, fs = formation_from_scenario(sc)
    prm = FormationParams.from_section(sc.section("formation"))
    vf = VariableFormation(fs, prm)
    assert vf.command().height == pytest.approx(1.0)  # square: the full 1 m
    vf.reset(1.0)  # gap 1 (1.0 m): ζ = 0.5
    cmd = vf.command()
    assert cmd.zeta == pytest.approx(0.5) and cmd.height == pytest.approx(0.75)
    vf.reset(0.5)  # gap 2 (0.5 m): the full line
    cmd = vf.command()
    assert cmd.zeta == pytest.approx(0.0) and cmd.height == pytest.approx(0.5) and not cmd.impassable
    assert np.allclose(cmd.offsets[:, 1], 0.0)
    # three formations: ζ_total runs over the whole set
    fs3 = FormationSet(shapes=(square(2.0), square(1.0), line(4, 0.5)), min_widths=M3)
    vf3 = VariableFormation(fs3, prm)
    vf3.reset(2.0)
    assert vf3.command().zeta_total == pytest.approx(0.5) and vf3.command().height == pytest.approx(0.75)
    assert height_from_zeta(np.array([-1.0, 0.0, 1.0, 2.0]), prm).tolist() == [0.5, 0.5, 1.0, 1.0]


def test_variable_formation_input_errors():
    with pytest.raises(ControllerValueError):
        VariableFormation(square(1.0))
    with pytest.raises(ControllerValueError, match="strictly decreasing"):
        zeta_from_width(1.0, (0.5, 1.5))
    with pytest.raises(ControllerValueError):
        blend_offsets(np.zeros((1, 4, 2)), 0.0)
