"""Surfaces as functions of position, parameter validation and overrides."""

import numpy as np
import pytest

import afmjax as aj
from afmjax import surfaces as S


def h(surface, x):
    return float(S.height(surface, np.float64(x)))


def test_surface_shapes():
    assert h(S.flat(6e-9), 1.0) == pytest.approx(6e-9)
    r = S.ramp(1e-9, 375e-9, 0.0, 1e-6)
    assert h(r, -1e-7) == pytest.approx(1e-9) and h(r, 0.5e-6) == pytest.approx(188e-9)
    assert h(r, 2e-6) == pytest.approx(375e-9)
    sq = S.square(5e-9, 15e-9, 200e-9, 4e-9)
    assert h(sq, 50e-9) == pytest.approx(15e-9) and h(sq, 150e-9) == pytest.approx(5e-9)
    assert h(sq, 2e-9) == pytest.approx(10e-9)  # halfway up the rising edge
    st = S.step(0.0, 10e-9, 1e-7, 0.0)
    assert h(st, 0.99e-7) == 0.0 and h(st, 1.01e-7) == pytest.approx(10e-9)
    sn = S.sinusoid(10e-9, 5e-9, 100e-9)
    assert h(sn, 25e-9) == pytest.approx(15e-9)
    pr = S.profile([0.0, 1e-7, 2e-7], [0.0, 4e-9, 2e-9])
    assert h(pr, 0.5e-7) == pytest.approx(2e-9) and h(pr, 3e-7) == pytest.approx(2e-9)
    mat = S.with_material(S.flat(0.0), [0.0, 1e-6], [1e9, 3e9])
    assert float(S.modulus(mat, 0.5e-6)) == pytest.approx(2e9)


def test_named_surfaces_span_the_length():
    for name in S.NAMED_SURFACES:
        s = S.named_surface(name, 1e-6, scan_speed=0.01)
        assert s.scan_speed == 0.01
    ramp = S.named_surface("ramp", 1e-6, scan_speed=0.01)
    assert h(ramp, 1e-6) == pytest.approx(375e-9)
    with pytest.raises(aj.ParameterError, match="surface"):
        S.named_surface("hills", 1e-6, scan_speed=0.0)


def test_material_map_changes_the_contact_force():
    # a softer sample half way: same geometry, lower peak repulsion on the soft half
    p = aj.get_preset("thesis-single").params
    stiff = S.flat(6e-9, scan_speed=0.0)
    soft = S.with_material(stiff, [0.0, 1.0], [1e9, 1e9])
    run = aj.make_run(p, dt=1e-9, periods=3, window=2)
    f_stiff = aj.summary(aj.simulate(p, stiff, run), p, run)["peak_force_nN"]
    f_soft = aj.summary(aj.simulate(p, soft, run), p, run)["peak_force_nN"]
    assert f_soft < 0.5 * f_stiff


def test_validation_names_the_field():
    p = aj.get_preset("tapping").params
    with pytest.raises(aj.ParameterError, match="nu_sample"):
        aj.apply_overrides(p, ["nu_sample=0.7"])
    with pytest.raises(aj.ParameterError, match="Q"):
        aj.apply_overrides(p, ["Q=1,2"])  # two values for one mode
    q = aj.apply_overrides(p, ["Q[0]=250", "base=4e-8"])
    assert q.Q[0] == 250 and q.base == 4e-8
    two = aj.apply_overrides(p, ["k=42,1000", "f=3e5,1.8e6", "Q=100,400"])
    assert two.n_modes == 2 and two.n_tones == 1
    with pytest.raises(aj.ParameterError, match="dt"):
        aj.make_run(p, dt=1e-6, periods=1, window=1)


def test_any_number_of_modes_runs():
    p = aj.apply_overrides(
        aj.get_preset("tapping").params, ["k=42,1600,12000", "f=2.85e5,1.79e6,5e6", "Q=100,300,500", "base=1e-6"]
    )
    run = aj.make_run(p, dt=2e-9, periods=10, window=8, start="free")
    s = aj.summary(aj.simulate(p, aj.flat(0.0), run), p, run)
    assert len(s["modes"]) == 3 and s["modes"][0]["amplitude_nm"] == pytest.approx(50.0, rel=5e-3)
