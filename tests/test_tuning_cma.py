"""CMA-ES baseline (tuning.cmaes): keeps its budget and reports the objective of what it returns."""

import numpy as np
import pytest

import afmjax as aj
import tuning


@pytest.fixture(scope="module")
def tiny():
    problem = tuning.make_problem(surfaces=("flat", "ramp"), periods=20.0, warm_periods=100.0)
    return tuning.replicate(tuning.prepare(problem), 2)


def test_cma_keeps_its_budget_and_its_best_is_what_it_says(tiny):
    found = tuning.cma_tune(tiny, {"kp": 1.0, "ki": 1e4}, evaluations=10, popsize=4, progress=False)
    assert found.evaluations <= 10 and len(found.history) >= 2
    assert np.all(np.diff(found.history) <= 0)  # the best so far never gets worse
    again = float(tuning.objective(tiny, tuple(found.gains), list(found.gains.values())))
    # one jitted vmapped call against a plain one: float32 rounding differs by ~1e-4 relative (40
    # impacting periods amplify it, measured in tests/test_tuning_sweep.py), not more
    assert again == pytest.approx(found.objective, rel=2e-3)


def test_cma_refuses_a_bad_start(tiny):
    with pytest.raises(aj.ParameterError, match="kp"):
        tuning.cma_tune(tiny, {"kp": -1.0}, evaluations=4, progress=False)
