"""Gradients of the smooth-mode objective against central differences, and the tuner's progress."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import afmjax as aj
import tuning
from tuning.autotune import autotune
from tuning.objective import objective

NAMES = ("kp", "ki")


@pytest.fixture(scope="module")
def surrogate():
    # the tuner's surrogate (r = 0.3, 200 ns contacts) over a 10-period window after the step's
    # edge region starts, in float64 so that differences of 1e-3 in log gain are resolved
    problem = tuning.make_problem(periods=10.0, surfaces=("step",), warm_periods=400.0)
    prep = tuning.prepare(problem, mode="smooth")
    return prep._replace(run=dataclasses.replace(prep.run, x64=True), initial=prep.initial.astype(jnp.float64))


@pytest.mark.parametrize("kp, ki", [(1.0, 1e4), (8.5, 1.9e5), (20.0, 1e4)])
def test_smooth_objective_gradient_matches_central_differences(surrogate, kp, ki):
    # (20, 1e4) sits next to the P loop's ultimate gain (ZN finds Ku ~ 31 on this problem).
    # Step 1e-4 in log gain: in the convergence study (steps 1e-2 .. 1e-6) the differences settled
    # to 5 digits from 1e-4 down at all three points with this surrogate (at (1, 1e4) the Kp
    # difference at 1e-3 still had the wrong sign: the objective is rough on that scale); with the
    # preset's r = 0.9 they had not settled even at 1e-6 near the edge. The AD value is the exact
    # local derivative either way.
    f = jax.jit(lambda lg: objective(surrogate, NAMES, jnp.exp(lg)))
    lg = jnp.log(jnp.array([kp, ki]))
    grad = np.asarray(jax.grad(lambda x: objective(surrogate, NAMES, jnp.exp(x)))(lg))
    h = 1e-4
    fd = np.array([(float(f(lg.at[i].add(h))) - float(f(lg.at[i].add(-h)))) / (2 * h) for i in range(2)])
    np.testing.assert_allclose(grad, fd, rtol=0.02)


@pytest.mark.parametrize("kp, ki", [(1.0, 1e4), (20.0, 1e4)])
def test_forward_and_reverse_mode_agree(surrogate, kp, ki):
    # the tuner's two derivative modes, in float64: one derivative, two orders of evaluation
    from tuning.autotune import value_and_gradient

    f = lambda lg: objective(surrogate, NAMES, jnp.exp(lg))  # noqa: E731
    lg = jnp.log(jnp.array([kp, ki]))
    v_r, g_r = jax.jit(value_and_gradient(f, "reverse"))(lg)
    v_f, g_f = jax.jit(value_and_gradient(f, "forward"))(lg)
    assert float(v_f) == float(v_r)
    np.testing.assert_allclose(np.asarray(g_f), np.asarray(g_r), rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(g_r))))
    with pytest.raises(aj.ParameterError, match="gradient"):
        value_and_gradient(f, "sideways")


def test_autotuner_lowers_the_exact_objective():
    problem = tuning.make_problem(periods=100.0, surfaces=("step",), warm_periods=300.0)
    exact, smooth = tuning.prepare(problem), tuning.prepare(problem, mode="smooth")
    result = autotune(smooth, exact, {"kp": 1.0, "ki": 1e4}, steps=4, eval_every=3, progress=False)
    first = result.history[0]["exact_objective"]
    assert result.objective <= first and np.isfinite(result.objective)
    assert [r["exact_objective"] is not None for r in result.history] == [True, False, False, True]
    # the smooth surrogate decreased along the way
    assert result.history[-1]["smooth_objective"] < result.history[0]["smooth_objective"]
    with pytest.raises(aj.ParameterError, match="kd"):
        autotune(smooth, exact, {"kd": 0.0}, steps=1, progress=False)


def test_truncated_objective_keeps_the_forward_value():
    # segments with the state handed on: the same run, so the same objective (float32 rounding
    # of the segment sums; measured 2e-5 on the default problem at Kp = 3, Ki = 2e4)
    problem = tuning.make_problem(periods=40.0, surfaces=("flat", "step"), warm_periods=300.0)
    smooth = tuning.prepare(problem, mode="smooth")
    lg = jnp.log(jnp.array([3.0, 2e4], jnp.float32))
    whole = float(objective(smooth, NAMES, jnp.exp(lg)))
    value, grad = jax.value_and_grad(lambda x: objective(smooth, NAMES, jnp.exp(x), truncate=10.0))(lg)
    assert float(value) == pytest.approx(whole, rel=1e-3)
    assert np.all(np.isfinite(np.asarray(grad)))
    with pytest.raises(aj.ParameterError, match="truncate"):
        objective(smooth, NAMES, jnp.exp(lg), truncate=15.0)
