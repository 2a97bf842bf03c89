"""The Gaussian-smoothing gradient (tuning.autotune.smoothed_gradient) and the tuner that uses it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import afmjax as aj
import tuning
from tuning.autotune import smoothed_gradient


def test_smoothing_of_a_quadratic_is_its_gradient():
    # f = x^T A x / 2 + b x: an antithetic difference is exactly u . grad f (the even terms
    # cancel), so the estimate is mean_k u_k u_k^T grad f, unbiased, with relative error
    # ~ sqrt(d / K) = 3 % at K = 4000 directions in d = 4; central differences give grad f exactly
    A = jnp.array([[3.0, 1.0, 0.0, 0.0], [1.0, 2.0, 0.5, 0.0], [0.0, 0.5, 1.0, 0.0], [0.0, 0.0, 0.0, 4.0]])
    b = jnp.array([1.0, -2.0, 0.5, 0.3])
    f = lambda x: 0.5 * x @ A @ x + b @ x  # noqa: E731
    x = jnp.array([0.3, -0.1, 0.7, 0.2])
    h = 1e-3
    central = np.array([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(4)])
    value, g = smoothed_gradient(f, directions=4000, sigma=0.5)(x, jax.random.key(0))
    assert float(value) == pytest.approx(float(f(x)))
    g = np.asarray(g)
    assert g @ central / (np.linalg.norm(g) * np.linalg.norm(central)) > 0.998
    assert np.linalg.norm(g - central) < 0.1 * np.linalg.norm(central)


def test_smoothing_tuner_judges_every_iteration_on_the_exact_runs():
    problem = tuning.make_problem(surfaces=("flat", "ramp"), periods=20.0, warm_periods=100.0)
    exact = tuning.replicate(tuning.prepare(problem), 2)
    start = {"kp": 1.0, "ki": 1e4}
    tuned = tuning.autotune(None, exact, start, steps=3, gradient="smoothing", directions=2, progress=False)
    # no surrogate (None: none is prepared): each iteration is 2 K + 1 exact evaluations, and its
    # value is the exact objective (the first iteration's evaluation also gives the objective's
    # scale: 3 evaluations, not 4)
    assert tuned.evaluations == {"gradients": 0, "exact": 3 * 5}
    assert all(row["exact_objective"] == row["smooth_objective"] for row in tuned.history)
    first = float(tuning.objective(exact, ("kp", "ki"), [1.0, 1e4]))
    assert tuned.history[0]["exact_objective"] == pytest.approx(first, rel=2e-3)  # two compilations' rounding
    assert tuned.objective <= tuned.history[0]["exact_objective"]
    with pytest.raises(aj.ParameterError, match="directions"):
        tuning.autotune(exact, exact, start, steps=1, gradient="smoothing", directions=0, progress=False)
    with pytest.raises(aj.ParameterError, match="smooth"):  # the AD gradients follow the surrogate
        tuning.autotune(None, exact, start, steps=1, gradient="reverse", progress=False)


def test_raced_chains_continue_the_best_and_count_every_evaluation():
    # two chains race a third of 6 steps (2 iterations each, their own smoothing directions); the
    # better one goes on from its best point for the other 4, so the work is (2 x 2 + 4) x (2 K + 1)
    problem = tuning.make_problem(surfaces=("flat", "ramp"), periods=20.0, warm_periods=100.0)
    exact = tuning.replicate(tuning.prepare(problem), 2)
    start = {"kp": 1.0, "ki": 1e4}
    raced = tuning.raced(None, exact, start, starts=2, steps=6, gradient="smoothing", directions=2, progress=False)
    assert len(raced.chains) == 2 and raced.chains[0] != raced.chains[1]  # different directions, different paths
    assert raced.evaluations == {"gradients": 0, "exact": (2 * 2 + 4) * 5}
    winner = int(np.argmin(raced.chains))
    assert all(row["chain"] == winner for row in raced.history[:2])
    assert all(row["chain"] == "continued" for row in raced.history[2:])
    assert raced.history[2]["exact_objective"] == pytest.approx(min(raced.chains), rel=1e-6)  # same point, same runs
    assert raced.objective <= min(raced.chains)
    assert [row["iteration"] for row in raced.history] == list(range(len(raced.history)))
    # the final pick's candidates, per chain: the loser's race, the winner's race and continuation
    assert len(raced.points) == 2 and len(raced.points[1 - winner]) == 2
    assert len(raced.points[winner]) == 2 + len(raced.history[2:])
    assert min(v for v, _ in raced.points[winner]) == pytest.approx(raced.objective)
    # race_fraction 1: both chains run every step, nothing goes on alone
    both = tuning.raced(
        None, exact, start, starts=2, steps=3, race_fraction=1.0, gradient="smoothing", directions=2, progress=False
    )
    assert [len(p) for p in both.points] == [3, 3] and both.evaluations == {"gradients": 0, "exact": 2 * 3 * 5}
    assert both.objective == pytest.approx(min(both.chains)) and "continued" not in {r["chain"] for r in both.history}
    with pytest.raises(aj.ParameterError, match="starts"):
        tuning.raced(exact, exact, start, starts=0, steps=3, gradient="smoothing", progress=False)


def test_a_race_of_fewer_directions_counts_its_own_and_continues_on_the_full():
    # three chains race 2 iterations of 1 pair each (3 evaluations), the winner goes on for 4 of
    # 2 pairs (5): each raced chain is the chain run alone with 1 pair, from its own seed
    problem = tuning.make_problem(surfaces=("flat", "ramp"), periods=20.0, warm_periods=100.0)
    exact = tuning.replicate(tuning.prepare(problem), 2)
    start = {"kp": 1.0, "ki": 1e4}
    kw = dict(gradient="smoothing", directions=2, progress=False, seed=3)
    raced = tuning.raced(None, exact, start, starts=3, steps=6, race_directions=1, **kw)
    assert raced.evaluations == {"gradients": 0, "exact": 3 * 2 * 3 + 4 * 5}
    for k in range(3):
        alone = tuning.autotune(None, exact, start, steps=2, **(kw | {"directions": 1, "seed": 3 + k}))
        assert raced.chains[k] == alone.objective
    same = tuning.raced(None, exact, start, starts=3, steps=6, race_directions=2, **kw)  # the continuation's
    plain = tuning.raced(None, exact, start, starts=3, steps=6, **kw)
    assert same.chains == plain.chains and same.objective == plain.objective
    with pytest.raises(aj.ParameterError, match="directions"):
        tuning.raced(None, exact, start, starts=2, steps=6, race_directions=0, **kw)


def test_lockstep_chains_are_the_chains_alone():
    # the race runs its chains' probes in one call per round; each chain's path is the one it
    # takes alone from the same seed (every run is its own trajectory under vmap: equal numbers)
    from tuning.autotune import _evaluators, _lockstep

    problem = tuning.make_problem(surfaces=("flat", "ramp"), periods=20.0, warm_periods=100.0)
    exact = tuning.replicate(tuning.prepare(problem), 2)
    start = {"kp": 1.0, "ki": 1e4}
    opts = dict(robust="mean", weights=(0.0, 0.0, 0.0), truncate=None, gradient="smoothing", directions=2, sigma=0.1)
    evaluators = _evaluators(None, exact, tuple(start), **opts)
    for stall in (None, 1):  # 1: a chain ends at its first iteration without a new best
        together = _lockstep(
            exact, [start, start], evaluators, starts=2, steps=4, seed=5, stall=stall, progress=False, directions=2
        )
        for k in range(2):
            alone = tuning.autotune(
                None, exact, start, steps=4, seed=5 + k, stall=stall, evaluators=evaluators, progress=False, **opts
            )
            assert [r["gains"] for r in together[k].history] == [r["gains"] for r in alone.history]
            assert together[k].objective == alone.objective
            values = [r["exact_objective"] for r in alone.history]
            worse = [i for i in range(1, len(values)) if values[i] >= min(values[:i])]
            ran = 4 if stall is None or not worse else worse[0] + 1  # through its first non-improving iteration
            assert len(values) == ran


def _driven(values, **options):
    """A smoothing chain (`_chain`) sent ``values`` in turn (a zero gradient): the points it asked
    for and its result."""
    from tuning.autotune import _chain

    opts = dict(steps=len(values), learning_rate=0.1, clip=1e9, eval_every=3, patience=4, directions=2) | options
    lower, upper = jnp.full(2, -20.0), jnp.full(2, 20.0)
    start = {"kp": 1.0, "ki": 1.0}
    chain = _chain(None, ("kp", "ki"), start, lower, upper, jnp.float32, gradient="smoothing", progress=False, **opts)
    asked, (x, _) = 0, next(chain)
    try:
        while True:
            asked += 1
            x, _ = chain.send((jnp.float32(values[asked - 1]), jnp.zeros(2, jnp.float32)))
    except StopIteration as stop:
        return asked, stop.value


def test_a_stalled_chain_ends_after_its_stall_and_keeps_its_best():
    # every iteration's value is exact on the same runs: 'stall' iterations in a row without a new
    # best end the chain; a new best (here the 5th value) resets the count; None runs every step
    values = [5.0, 4.0, 4.5, 4.6, 3.0, 3.5, 3.6, 3.7, 3.8]
    assert _driven(values, stall=2)[0] == 4  # 4.5, 4.6 after the best 4.0
    asked, result = _driven(values, stall=3)
    assert asked == 8 and result.objective == 3.0  # 3.5, 3.6, 3.7 after the best 3.0
    assert _driven(values, stall=None)[0] == len(values)
    assert _driven([1.0] + [float("nan")] * 4, stall=2)[0] == 3  # a non-finite value is no new best
    with pytest.raises(aj.ParameterError, match="stall"):
        tuning.raced(None, None, {"kp": 1.0}, starts=2, steps=6, stall=0, gradient="smoothing", progress=False)
    with pytest.raises(aj.ParameterError, match="directions"):  # named before any run, as autotune names it
        tuning.raced(None, None, {"kp": 1.0}, starts=2, steps=6, directions=0, gradient="smoothing", progress=False)


def test_a_rejected_step_is_taken_back_half_way_without_rerunning_its_origin():
    # the chain as a generator, sent the values and gradients of f(x) = |x - 3|^2 in log units:
    # Adam's first step of learning rate 8 moves each coordinate ~8, past the minimum, and raises f
    from tuning.autotune import _chain

    target = np.array([3.0, -1.0])
    f = lambda x: float(np.sum((np.asarray(x) - target) ** 2))  # noqa: E731
    grad = lambda x: jnp.asarray(2.0 * (np.asarray(x) - target), jnp.float32)  # noqa: E731
    lower, upper = jnp.full(2, -20.0), jnp.full(2, 20.0)
    chain = _chain(
        None,
        ("kp", "ki"),
        {"kp": 1.0, "ki": 1.0},
        lower,
        upper,
        jnp.float32,
        steps=4,
        learning_rate=8.0,
        clip=1e9,
        eval_every=1,
        patience=10,
        gradient="smoothing",
        directions=2,
        progress=False,
    )
    asked = []
    x, _ = next(chain)
    try:
        while True:
            asked.append(np.asarray(x, float))
            x, _ = chain.send((jnp.float32(f(x)), grad(x)))
    except StopIteration as stop:
        result = stop.value
    x0, x1, x2 = asked[:3]
    assert f(x1) > 1.02 * f(x0)  # the first step overshot
    np.testing.assert_allclose(x2, 0.5 * (x0 + x1), rtol=1e-6)  # back half way, x0 not asked again
    assert len(asked) == 4 and result.objective == pytest.approx(min(f(a) for a in asked), rel=1e-6)  # float32
