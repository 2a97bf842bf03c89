"""Batches split over host devices, and the batched state layout: the same numbers either way."""

import dataclasses
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

import afmjax as aj
import tuning
from tuning.objective import loop_sums

_SPLIT = """
import sys, numpy as np
import afmjax as aj
assert aj.devices.use_host_cores(2) == 2
import jax, jax.numpy as jnp
import tuning
from tuning.objective import combine, configure, surface_metrics
prep = tuning.prepare(tuning.make_problem(surfaces=("flat", "square"), periods=10.0, warm_periods=100.0))
def loss(x):
    params, control = configure(prep, ("kp", "ki"), x)
    return combine(surface_metrics(prep, control, params=params))
x = jnp.asarray([[1.0, 1e4], [3.0, 3e4], [14.1, 6.6e4], [0.5, 5e3], [6.0, 1e5]], jnp.float32)  # 5: padded to 6
one = jax.jit(jax.vmap(loss))(x)
two = jax.jit(aj.devices.spread_vmap(loss))(x)
np.savez(sys.argv[1], one=np.asarray(one), two=np.asarray(two))
"""


def test_a_batch_split_over_two_devices_gives_the_same_values(tmp_path):
    target = str(tmp_path / "split.npz")
    subprocess.run([sys.executable, "-c", _SPLIT, target], check=True)
    data = np.load(target)
    assert data["one"].shape == data["two"].shape == (5,)
    assert np.all(np.isfinite(data["one"]))
    # each device runs the same program on its share: the very same arithmetic
    np.testing.assert_array_equal(data["two"], data["one"])


def test_spread_vmap_is_vmap_on_one_device():
    f = aj.devices.spread_vmap(lambda a, b: a * b + 1.0)
    a, b = jnp.arange(5.0), jnp.ones(5)
    np.testing.assert_array_equal(np.asarray(f(a, b)), np.asarray(a * b + 1.0))


def test_batched_layout_gives_the_packed_layouts_trajectories():
    prep = tuning.prepare(tuning.make_problem(surfaces=("square",), periods=10.0, warm_periods=100.0))
    surface = jax.tree.map(lambda a: a[0], prep.surfaces)
    kps = jnp.asarray([1.0, 14.1, 30.0], jnp.float32)  # gentle, ZN-like, oscillating
    out = {}
    for batched in (False, True):
        for observe in ("loop", "full"):
            run = dataclasses.replace(prep.run, batched=batched, observe=observe)

            def one(kp, run=run):
                control = dataclasses.replace(prep.control, kp=kp, ki=6.6e4)
                r = aj.simulate(prep.params, surface, run, initial=prep.initial[0], control=control)
                return r.trace.base, r.trace.estimate, loop_sums(r, prep.params)

            out[batched, observe] = [np.asarray(a) for a in jax.jit(jax.vmap(one))(kps)]
    # the tuner's observation: each slot a buffer of its own moves the numbers, not the arithmetic
    for a, b in zip(out[False, "loop"], out[True, "loop"], strict=True):
        np.testing.assert_array_equal(b, a)
    # the full observation emits and restacks every state; XLA fuses that step differently, which
    # rounds differently in float32 (1 ulp, ~6e-8, in some steps), amplified by the impacting
    # orbit over these 4400 steps: measured <= 3.4e-6 relative (base, estimate, loop sums); 2e-5
    # leaves 6x, and is ~1e-4 of the replicas' 20-50 % scatter of the ISE
    for a, b in zip(out[False, "full"], out[True, "full"], strict=True):
        np.testing.assert_allclose(b, a, rtol=2e-5, atol=1e-9)


def test_lane_padding_rounds_batches_past_one_vector_up_to_whole_vectors():
    assert aj.devices.lanes(np.float32) == 8 and aj.devices.lanes(np.float64) == 4
    multiple = aj.devices._lane_multiple
    # a batch within one vector stays as it is (padding it only added work); past one, whole vectors
    assert [multiple(n, 8) for n in (1, 3, 8, 9, 16, 105, 108, 112)] == [1, 3, 8, 16, 16, 112, 112, 112]


def test_lane_vmap_pads_without_changing_a_trajectory():
    prep = tuning.prepare(tuning.make_problem(surfaces=("square",), periods=10.0, warm_periods=100.0))
    surface = jax.tree.map(lambda a: a[0], prep.surfaces)
    kps = jnp.linspace(1.0, 30.0, 11, dtype=jnp.float32)  # 11: padded to 16, 5 copies of the last

    def one(kp):
        control = dataclasses.replace(prep.control, kp=kp, ki=6.6e4)
        r = aj.simulate(prep.params, surface, prep.run, initial=prep.initial[0], control=control)
        return r.trace.estimate, loop_sums(r, prep.params)

    plain = [np.asarray(a) for a in jax.jit(jax.vmap(one))(kps)]
    padded = [np.asarray(a) for a in jax.jit(aj.devices.lane_vmap(one))(kps)]
    assert [p.shape[0] for p in padded] == [11, 11]
    # each trajectory's arithmetic is elementwise over the batch, and the AVX cap leaves no fused
    # multiply-add to fall differently in the padded vectors: the very same numbers
    for a, b in zip(plain, padded, strict=True):
        np.testing.assert_array_equal(b, a)
    spread = [
        np.asarray(a) for a in jax.jit(aj.devices.spread_vmap(one, lane_pad=True, devices=jax.devices()[:1]))(kps)
    ]
    for a, b in zip(plain, spread, strict=True):
        np.testing.assert_array_equal(b, a)
