"""The tuning problem over several lines: the raster inside the objective, feedforward tunable."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import afmjax as aj
import tuning
from tuning.objective import configured, surface_metrics, window_sums
from tuning.problem import JUDGED_FROM, line_shift_of, prepare

PERIODS = 40.0


@pytest.fixture(scope="module")
def prepared():
    problem = tuning.make_problem(lines=3, periods=PERIODS, warm_periods=300, surfaces=("flat", "square"))
    return prepare(problem)


def test_lines_are_validated():
    with pytest.raises(aj.ParameterError, match="lines"):
        tuning.make_problem(lines=0)
    with pytest.raises(aj.ParameterError, match="line_shift"):
        tuning.make_problem(lines=2, line_shift=-1e-9)
    problem = tuning.make_problem(lines=2, periods=300)
    # 0.5 % of the line the 300 periods cover at 1 mm/s
    assert line_shift_of(problem) == pytest.approx(0.005 * 1e-3 * 300 / 284998.3, rel=1e-4)


def test_a_problem_over_lines_carries_feedforward_off(prepared):
    assert prepared.spec.feedforward and prepared.control.ff_gain == 0.0


def test_the_objective_sums_the_judged_lines_of_the_raster(prepared):
    # by hand: line k is the surface moved k shifts along the line, the scans after the first
    # line's pair are summed; the objective's metrics must be those of that raster
    names, values = ("kp", "ki", "ff_gain", "ff_lead", "ff_bandwidth"), [2.0, 3e4, 0.3, 5e-6, 2e4]
    prep, control = configured(prepared, names, values)
    metrics = np.asarray(surface_metrics(prep, control))
    s = 1  # the square wave
    surface = jax.tree.map(lambda a: a[s], prep.surfaces)
    n = prep.problem.lines
    lines = jax.tree.map(lambda a: np.stack([np.asarray(a)] * n), surface)
    lines = dataclasses.replace(lines, x_start=surface.x_start - line_shift_of(prep.problem) * np.arange(n))
    r = aj.raster(prep.params, lines, prep.run, prep.initial[s], control)
    sums = [np.asarray(window_sums(r.acc[k], prep.params)) for k in range(2 * JUDGED_FROM, 2 * n)]
    ise = sum(x[0] for x in sums)
    assert metrics[s, 0] == pytest.approx(float(ise), rel=1e-5)
    # the learned profiles are not zero, and the first line's pair is left out
    assert np.ptp(np.asarray(r.profile[2])) > 0
    first = np.asarray(window_sums(r.acc[0], prep.params))[0]
    assert metrics[s, 0] != pytest.approx(float(ise + first), rel=1e-3)


def test_feedforward_methods_need_lines():
    problem = tuning.make_problem(periods=PERIODS, warm_periods=300, surfaces=("flat",))
    with pytest.raises(aj.ParameterError, match="lines"):
        tuning.compare(problem, methods=("zn-ff",), replicas=2, progress=False, references=False, held_out=False)


def test_an_ad_truncation_is_refused_over_lines(prepared):
    _, control = configured(prepared, ("kp", "ki"), jnp.array([2.0, 3e4]))
    with pytest.raises(aj.ParameterError, match="truncate"):
        surface_metrics(prepared, control, truncate=10.0)
