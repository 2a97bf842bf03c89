"""The self-retuning loop in the tuning problem: judged alike with the schedule off, its tuner's start and bounds."""

import numpy as np
import pytest

import afmjax as aj
import tuning
from tuning.methods import ADAPT_START, REGISTRY, Context
from tuning.objective import BOUNDS, surface_metrics, with_gains
from tuning.problem import prepare

PERIODS = 40.0


@pytest.fixture(scope="module")
def problems():
    kw = dict(lines=2, periods=PERIODS, warm_periods=300, surfaces=("flat", "square"))
    return prepare(tuning.make_problem(**kw)), prepare(tuning.make_problem(**kw, adapt=True))


def test_an_adapt_problem_judges_fixed_loops_as_the_fixed_problem(problems):
    # every method is judged on the adapt problem's loop; a pick without a schedule
    # (adapt_height 0) must score there bit for bit as on the fixed loop
    fixed, adaptive = problems
    assert adaptive.spec.adapt and not fixed.spec.adapt
    names, values = ("kp", "ki", "ff_gain", "ff_lead"), np.asarray([2.0, 3e4, 0.3, 5e-6], np.float32)
    a = np.asarray(surface_metrics(adaptive, with_gains(adaptive.control, names, values)))
    b = np.asarray(surface_metrics(fixed, with_gains(fixed.control, names, values)))
    np.testing.assert_array_equal(a, b)
    # and a schedule that is on changes the runs (the square's lines are tall against 0.1 nm)
    on = names + ("kp_tall", "ki_tall", "ff_gain_tall", "adapt_height")
    vals = np.concatenate([values, np.asarray([6.0, 1e5, 0.05, 1e-10], np.float32)])
    c = np.asarray(surface_metrics(adaptive, with_gains(adaptive.control, on, vals)))
    assert not np.array_equal(a[1], c[1])


def test_grad_adapt_needs_an_adapt_problem(problems):
    fixed, _ = problems
    ctx = Context(fixed.problem, fixed, fixed, {}, 1, "mean", {"start": {}}, False, {})
    with pytest.raises(aj.ParameterError, match="adapt"):
        REGISTRY["grad-adapt"](ctx)


def test_grad_adapt_bounds_cover_its_start():
    for name in ("kp_tall", "ki_tall", "ff_gain_tall", "adapt_height"):
        lo, hi = BOUNDS[name]
        assert 0 < lo < hi
    assert BOUNDS["adapt_height"][0] < ADAPT_START["adapt_height"] < BOUNDS["adapt_height"][1]
