"""Sweeps: chunked, resumable without recomputing, the same on 2 host devices as on one."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import afmjax as aj
import tuning
from afmjax import xla_loops

# a short problem: 2 surfaces, runs of 40 periods after a 150-period engagement
SMALL = dict(surfaces=("flat", "step"), periods=40.0, warm_periods=150.0)


@pytest.fixture(scope="module")
def prep():
    return tuning.prepare(tuning.make_problem(**SMALL))


def test_log_grid_and_bad_axes():
    names, values = tuning.log_grid(kp=(0.1, 1.0, 2), ki=(1e3, 1e5, 3))
    assert names == ("kp", "ki") and values.shape == (6, 2)
    assert np.allclose(values[:3, 0], 0.1) and np.allclose(values[:3, 1], [1e3, 1e4, 1e5])
    with pytest.raises(aj.ParameterError, match="ki"):
        tuning.log_grid(ki=(1e4, 1e3, 3))


def test_interrupted_sweep_resumes_without_recomputing(prep, tmp_path):
    names, values = tuning.log_grid(ki=(2e3, 2e4, 5))
    whole, stats = tuning.sweep(prep, names, values, chunk=2, progress=False)
    assert stats == {"computed": 3, "loaded": 0} and np.all(np.isfinite(whole))
    out = str(tmp_path / "sweep")
    part, stats = tuning.sweep(prep, names, values, chunk=2, out=out, max_chunks=2, progress=False)
    assert stats["computed"] == 2 and np.all(np.isnan(part[4:]))  # "killed" after two chunks
    assert sorted(os.listdir(out)) == ["chunk_00000.npz", "chunk_00001.npz", "meta.json"]
    meta = json.load(open(os.path.join(out, "meta.json")))
    assert meta["names"] == ["ki"] and meta["problem"]["surfaces"] == ["flat", "step"]
    resumed, stats = tuning.sweep(prep, names, values, chunk=2, out=out, progress=False)
    assert stats == {"computed": 1, "loaded": 2}
    assert np.array_equal(resumed, whole)  # same compiled function, same numbers
    with pytest.raises(Exception, match="out"):  # another grid into the same folder is refused
        tuning.sweep(prep, names, values * 2, chunk=2, out=out, progress=False)


def test_a_sweep_of_one_chunk_runs_its_own_points_only(prep, monkeypatch):
    # a grid smaller than the chunk is not padded to the chunk's size (that ran up to twice the
    # work); the values equal the chunked sweep's (the batched runs do not depend on the batch)
    names, values = tuning.log_grid(ki=(2e3, 2e4, 5))
    module = sys.modules["tuning.sweep"]
    blocks, run_chunk = [], module.run_chunk
    monkeypatch.setattr(
        module, "run_chunk", lambda p, n, block, *a, **k: blocks.append(block.shape) or run_chunk(p, n, block, *a, **k)
    )
    one, stats = tuning.sweep(prep, names, values, chunk=64, progress=False)
    assert stats == {"computed": 1, "loaded": 0} and blocks == [(5, 1)]
    chunked, _ = tuning.sweep(prep, names, values, chunk=2, progress=False)
    assert blocks[1:] == [(2, 1)] * 3  # several chunks: the last one padded to the chunk's size
    assert np.array_equal(one, chunked)


def test_replicated_sweep_gives_replica_means_per_surface(prep):
    # replicas multiply the runs, not the surfaces: each point's metrics are the replicas' mean,
    # the same numbers the judging evaluation gives for that point
    names, values = tuning.log_grid(ki=(2e3, 2e4, 2))
    rep = tuning.replicate(prep, 2)
    metrics, _ = tuning.sweep(rep, names, values, chunk=2, progress=False)
    assert metrics.shape == (2, 2, len(tuning.METRICS))
    direct = tuning.evaluate(rep, {"ki": values[1, 0]}).metrics
    # two compilations (vmapped over points, or not) round float32 differently and the impacting
    # loop amplifies that to ~1e-4 relative in 40 periods (measured); the two surfaces' ISEs are
    # 5e4 apart, so 2e-3 still tells a mean per surface from a mix of surfaces or replicas
    assert direct[1, 0] > 1e3 * direct[0, 0]
    # the tracking metrics; the sample's are counts of impacts, where that rounding can add or
    # drop one grazing tap in a run (measured: 3.5 against 3.75 impacts per replica mean)
    track = len(tuning.METRICS) - len(tuning.SAMPLE_METRICS)
    assert np.allclose(metrics[1][:, :track], direct[:, :track], rtol=2e-3, atol=1e-12)


def test_surface_by_surface_gives_the_batched_surfaces_numbers(prep):
    # the sweep's layout (each surface a constant of its replicas' vmap) and the tuner's (every
    # run vmapped with its surface) are two programs: without FMA (`afmjax.xla_loops`) they give
    # the same bits; thermal replicas, so that the keys are split with the states
    rep = tuning.replicate(prep, 2, noise="thermal")
    from tuning.objective import surface_metrics, with_gains

    kis = np.array([[2e3], [2e4]], dtype=np.float32)

    def per(by):
        return jax.jit(
            jax.vmap(
                lambda v: surface_metrics(rep, with_gains(rep.control, ("ki",), v), per_replica=True, by_surface=by)
            )
        )(kis)

    a, b = np.asarray(per(False)), np.asarray(per(True))
    assert a.shape == (2, 2, 2, len(tuning.METRICS)) and np.all(np.isfinite(a[..., 0]))
    assert not np.array_equal(a[:, :, 0], a[:, :, 1])  # the replicas differ
    if xla_loops.in_effect():
        np.testing.assert_array_equal(b, a)
    else:  # with FMA, where it falls depends on the program: float32 rounding, amplified
        np.testing.assert_allclose(b, a, rtol=2e-3, atol=1e-12)


def test_points_inside_the_runs_give_each_points_numbers(prep):
    # the sweep's evaluator batches the points inside every run (`points_metrics`: a step's
    # arrays (replicas, points)), not each point's replicas inside a vmap over points: the same
    # arithmetic, so the same bits as the vmap of `surface_metrics` over the points
    from tuning.objective import points_metrics, surface_metrics, with_gains

    rep = tuning.replicate(prep, 3, noise="instrument")
    names, values = ("kp", "ki"), np.array([[1.0, 2e3], [4.0, 2e4], [9.0, 5e4]], dtype=np.float32)
    inside = np.asarray(jax.jit(lambda vs: points_metrics(rep, names, vs))(values))
    outside = np.asarray(
        jax.jit(jax.vmap(lambda v: surface_metrics(rep, with_gains(rep.control, names, v), by_surface=True)))(values)
    )
    assert inside.shape == (3, 2, len(tuning.METRICS)) and np.all(np.isfinite(inside[..., 0]))
    assert not np.array_equal(inside[0], inside[1])  # the points differ
    if xla_loops.in_effect():
        np.testing.assert_array_equal(inside, outside)
    else:  # with FMA, where it falls depends on the program: float32 rounding, amplified
        np.testing.assert_allclose(inside, outside, rtol=2e-3, atol=1e-12)


def test_a_chunk_of_one_point_runs_as_in_a_batch(prep):
    # XLA compiles a batch of one as scalars, another program: the chunk is padded to 2 points
    names, values = tuning.log_grid(ki=(2e3, 2e4, 2))
    ones, _ = tuning.sweep(prep, names, values, chunk=1, progress=False)
    both, _ = tuning.sweep(prep, names, values, chunk=2, progress=False)
    np.testing.assert_array_equal(ones, both)


def test_replica_sets_with_an_offset_are_disjoint(prep):
    # the judging runs (offset 0) and the selection runs (offset R) share no initial state, and
    # replicating a replicated problem starts again from the engaged state (float32 states of
    # ~20 nm round a 1e-3 nm step to ~1e-3 of itself)
    from tuning.problem import REPLICA_DZ_NM

    judge, select = tuning.replicate(prep, 3), tuning.replicate(prep, 3, offset=3)
    dz_judge = np.asarray(judge.initial[:3, 0] - prep.initial[0, 0]) / REPLICA_DZ_NM
    dz_select = np.asarray(select.initial[:3, 0] - prep.initial[0, 0]) / REPLICA_DZ_NM
    assert np.allclose(dz_judge, [0, 1, 2], atol=1e-2) and np.allclose(dz_select, [3, 4, 5], atol=1e-2)
    again = tuning.replicate(select, 2)
    assert np.allclose(np.asarray(again.initial[:2, 0] - prep.initial[0, 0]) / REPLICA_DZ_NM, [0, 1], atol=1e-2)
    with pytest.raises(aj.ParameterError, match="offset"):
        tuning.replicate(prep, 2, offset=-1)


def test_regimes_label_each_point():
    setpoint = 45.0
    m = np.zeros((4, 2, len(tuning.METRICS)))
    m[1, 1, 4] = 1.0  # late spread 1 nm > 1 % of A_r
    m[2, 0, 2] = 0.2  # probe lost 20 % of the run
    m[3, 1, 0] = np.nan
    assert tuning.regimes(m, setpoint).tolist() == [0, 1, 2, 3]


_TWO_DEVICES = """
import os, sys, numpy as np
from afmjax import xla_loops
# afmjax's own XLA options (no FMA: a point's arithmetic is then the same in any program)
os.environ["XLA_FLAGS"] = " ".join(["--xla_force_host_platform_device_count=2", *xla_loops.options()])
import jax
assert len(jax.devices()) == 2
import tuning
prep = tuning.prepare(tuning.make_problem(**{small}))
names, values = tuning.log_grid(ki=(2e3, 2e4, 5))
one, _ = tuning.sweep(prep, names, values, chunk=2, progress=False, devices=jax.devices()[:1])
two, _ = tuning.sweep(prep, names, values, chunk=2, progress=False)
np.savez(sys.argv[1], one=one, two=two)
"""


def test_two_host_devices_give_the_same_sweep(tmp_path):
    target = str(tmp_path / "sweeps.npz")
    subprocess.run([sys.executable, "-c", _TWO_DEVICES.format(small=SMALL), target], check=True)
    data = np.load(target)
    assert np.all(np.isfinite(data["one"]))
    # each point runs the same arithmetic wherever it is placed (afmjax's XLA options: no FMA)
    np.testing.assert_array_equal(data["two"], data["one"])
