"""CMA-ES baseline (tuning.cmaes): keeps its budget and reports the objective of what it returns."""

import dataclasses

import jax
import jax.numpy as jnp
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


def test_a_tuned_q_effective_is_selected_from_the_state_it_is_judged_from(tiny):
    # compare judges a tuned Q_eff on runs engaged at that Q_eff (prepare with q_effective); the
    # tuners' objective must start from the same engaged state, not from the one engaged without
    # Q-control (from that one, CMA-ES at 4x picked a loop that judged 450x worse than it selected)
    q = 10.0
    problem = tiny.problem
    judged = tuning.replicate(tuning.prepare(dataclasses.replace(problem, q_effective=q)), 2)
    names, values = ("kp", "ki", "q_effective"), [1.0, 1e4, q]
    tuned, _ = tuning.configured(tiny, names, values)
    # the same engaging run on the same instrument, outside jit: the same operations
    np.testing.assert_allclose(np.asarray(tuned.initial), np.asarray(judged.initial), rtol=1e-6, atol=1e-9)
    assert not np.allclose(np.asarray(tiny.initial), np.asarray(judged.initial), rtol=1e-3)  # engaging moved it
    inside = float(jax.jit(lambda v: tuning.objective(tiny, names, v))(jnp.asarray(values)))
    on_judged = float(tuning.objective(judged, ("kp", "ki"), values[:2]))
    # jitted against plain: float32 rounding of 100 engaging and 20 tracking periods of an
    # impacting orbit, ~1e-4 relative (as above), not the state engaged without Q-control
    assert inside == pytest.approx(on_judged, rel=2e-3)


def test_thermal_replicas_keep_their_temperature_under_a_tuned_q_effective(tiny):
    thermal = tuning.replicate(tiny, 2, noise="thermal", temperature=300.0)
    tuned, _ = tuning.configured(thermal, ("kp", "q_effective"), [1.0, 10.0])
    # Q-control is applied to the instrument before it (`plain`): the replicas' thermal force
    # must survive it, or every replica would run the same noiseless history
    assert float(tuned.params.temperature) == 300.0
