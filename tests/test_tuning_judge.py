"""The compiled judge (`tuning.compare.evaluate`): the numbers of the runs it judges, compiled once
per judged problem."""

import jax
import numpy as np

import tuning
from tuning.judge import _judging, evaluate
from tuning.objective import configured, surface_metrics


def test_the_judge_gives_the_runs_metrics_and_is_compiled_once_per_problem():
    prep = tuning.prepare(tuning.make_problem(surfaces=("flat", "square"), periods=10.0, warm_periods=100.0))
    judge = tuning.replicate(prep, 3, noise="instrument")
    gains = {"kp": 3.0, "ki": 3e4}
    judged = evaluate(judge, gains, traces=True)

    def plain(values):  # the gains traced, as the judge takes them
        tuned, control = configured(judge, tuple(gains), values)
        return surface_metrics(tuned, control, per_replica=True)

    runs = np.asarray(jax.jit(plain)(np.asarray([3.0, 3e4])))
    assert judged.runs.shape == runs.shape == (2, 3, len(tuning.METRICS))
    # the tests run on one device, where the split is plain vmap: the same program, the same arithmetic
    assert len(jax.devices()) == 1
    np.testing.assert_array_equal(judged.runs, runs)
    assert judged.traces.shape[0] == 2 and np.all(np.isfinite(judged.traces))
    # every method judged on this problem reuses the compiled judge; another problem compiles its own
    assert _judging(judge, ("kp", "ki"), True) is _judging(judge, ("kp", "ki"), True)
    assert _judging(tuning.replicate(prep, 3, noise="instrument"), ("kp", "ki"), True) is not _judging(
        judge, ("kp", "ki"), True
    )
