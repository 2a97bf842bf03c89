"""The lean observations (``observe='loop'``, ``observe='tones'``) against the full one, and the
fused profile look-up against numpy's interpolation."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import afmjax as aj
import tuning
from afmjax.reductions import Acc
from tuning.objective import loop_sums


@pytest.fixture(scope="module")
def prepared():
    # a short problem: 20-period tracking runs after a 200-period engagement
    return tuning.prepare(tuning.make_problem(periods=20.0, warm_periods=200.0))


def test_loop_observation_matches_the_full_one(prepared):
    prep = prepared
    # a run that ends inside a chunk: the lean scan runs whole chunks, its last one's steps past
    # the end leaving the carry as it was, which must give the full scan's numbers bit for bit
    assert prep.run.n_steps % prep.run.chunk != 0
    control = dataclasses.replace(prep.control, kp=14.1, ki=6.6e4)  # ZN-like: impacts and motion
    runs = {o: dataclasses.replace(prep.run, observe=o) for o in ("full", "loop")}
    A = Acc(prep.params.n_modes, prep.params.n_tones, True)
    for i in range(prep.initial.shape[0]):  # flat, ramp, square
        surface = jax.tree.map(lambda a, i=i: a[i], prep.surfaces)
        res = {
            o: aj.simulate(prep.params, surface, r, initial=prep.initial[i], control=control) for o, r in runs.items()
        }
        full, lean = res["full"], res["loop"]
        # the same step function: the trajectory is bit-identical
        np.testing.assert_array_equal(np.asarray(full.state), np.asarray(lean.state))
        for a, b in zip(full.trace[:5], lean.trace[:5], strict=True):  # every field but the harmonics
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(full.counters), np.asarray(lean.counters))
        # the sums differ only by float32 summation order (records of <= 256 steps added with a
        # compensation, chunks of 256 vectorised): ~1e-6 relative, 1e-5 allows 10x
        a, b = np.asarray(full.acc[A.block("loop")]), np.asarray(lean.acc[A.block("loop")])
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-12)
        np.testing.assert_allclose(
            np.asarray(loop_sums(lean, prep.params)), np.asarray(loop_sums(full, prep.params)), rtol=1e-5
        )
        # what the lean run does not observe is NaN, not a plausible number
        assert np.isnan(np.asarray(lean.acc[A.index("sum_z")]))
        assert np.all(np.isnan(np.asarray(lean.trace.harmonics)))


def test_image_observation_adds_the_records_harmonics(prepared):
    # observe='image' is 'loop' with each record's tone harmonics summed in the step loop: the
    # trajectory and the loop's sums are the loop observation's bit for bit, the harmonics the full
    # one's to float32 summation order (a record's 2 x k products summed in another order:
    # ~1e-6 of the amplitude, 1e-5 allows 10x)
    prep = prepared
    control = dataclasses.replace(prep.control, kp=14.1, ki=6.6e4)
    runs = {o: dataclasses.replace(prep.run, observe=o) for o in ("full", "loop", "image")}
    hits = 0
    for i in range(prep.initial.shape[0]):
        surface = jax.tree.map(lambda a, i=i: a[i], prep.surfaces)
        res = {
            o: aj.simulate(prep.params, surface, r, initial=prep.initial[i], control=control) for o, r in runs.items()
        }
        for a, b in zip(res["loop"].trace[:5], res["image"].trace[:5], strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(res["loop"].acc), np.asarray(res["image"].acc))
        np.testing.assert_array_equal(np.asarray(res["full"].counters), np.asarray(res["image"].counters))
        full, image = np.asarray(res["full"].trace.harmonics), np.asarray(res["image"].trace.harmonics)
        assert image.shape == full.shape and np.all(np.isfinite(image))
        np.testing.assert_allclose(image, full, rtol=0, atol=1e-5 * np.max(np.abs(full)))
        hits += int(np.sum(np.asarray(res["image"].trace.impacts)))
    assert hits > 0  # the runs tap: the harmonics are those of an impacting orbit
    with pytest.raises(aj.ParameterError, match="observe"):
        aj.make_run(prep.params, dt=prep.run.dt, periods=5.0, observe="image")


@pytest.mark.parametrize("preset", ["tapping", "thesis-bimodal"])
def test_tones_observation_matches_the_full_one(preset):
    # a free lever over a flat sample close enough to tap: one tone, and bimodal's two
    pre = aj.get_preset(preset)
    p = aj.replace(pre.params, base=0.8 * float(np.asarray(pre.params.drive_amplitude).sum()))
    runs = {o: aj.make_run(p, dt=pre.dt, periods=12, window=6, impact="none", observe=o) for o in ("full", "tones")}
    res = {o: aj.simulate(p, aj.flat(0.0), r) for o, r in runs.items()}
    full, lean = res["full"], res["tones"]
    np.testing.assert_array_equal(np.asarray(full.state), np.asarray(lean.state))  # the same steps
    assert int(lean.counters[2]) == -1
    # the harmonic sums differ only by float32 summation order (records added with a
    # compensation against chunks vectorised): ~1e-6 relative, 1e-5 allows 10x
    for a, b in zip(aj.tone_lockin(full, p), aj.tone_lockin(lean, p), strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)
    A = Acc(p.n_modes, p.n_tones)
    assert np.asarray(lean.acc[A.index("count")]) == np.asarray(full.acc[A.index("count")])
    assert np.isnan(np.asarray(lean.acc[A.index("dissipated")]))  # not observed: NaN
    assert np.isnan(np.asarray(lean.acc[A.block("mode_sin")])).all()


def test_loop_observation_needs_a_loop():
    p = aj.get_preset("tapping").params
    with pytest.raises(aj.ParameterError, match="observe"):
        aj.make_run(p, dt=8e-9, periods=2, observe="loop")
    with pytest.raises(aj.ParameterError, match="observe"):
        aj.make_run(p, dt=8e-9, periods=2, observe="everything")


def test_loop_observation_flags_divergence(prepared):
    prep = prepared
    # a NaN gain poisons the base at the first controller sample: the state is NaN from then on
    control = dataclasses.replace(prep.control, kp=float("nan"))
    surface = jax.tree.map(lambda a: a[0], prep.surfaces)
    lean = aj.simulate(prep.params, surface, prep.run, initial=prep.initial[0], control=control)
    full = aj.simulate(
        prep.params, surface, dataclasses.replace(prep.run, observe="full"), initial=prep.initial[0], control=control
    )
    first_full = int(full.counters[2])
    assert first_full >= 0
    # the lean run reports the end of the record in which the full run saw the first bad step
    k = prep.run.record_every
    assert int(lean.counters[2]) == min((first_full // k + 1) * k - 1, prep.run.n_steps - 1)
    with pytest.raises(aj.SimulationDiverged):
        aj.check_finite(lean, prep.run)


@pytest.mark.parametrize("size", [16, 64])  # the select chain and the binary search
def test_profile_lookup_matches_numpy_interp(size):
    rng = np.random.default_rng(3)
    xp = np.sort(rng.uniform(0.0, 10.0, size))
    fp = rng.normal(size=size)
    x = np.concatenate([rng.uniform(-2.0, 12.0, 500), xp, [xp[0] - 1.0, xp[-1] + 1.0]])
    value, slope = aj.surfaces.interp(jnp.asarray(x), jnp.asarray(xp), jnp.asarray(fp))
    np.testing.assert_allclose(np.asarray(value), np.interp(x, xp, fp), rtol=1e-5, atol=1e-5)
    # the slope is the segment's (0 beyond the ends), what jax.jvp of jnp.interp gives
    grad = jax.vmap(jax.grad(lambda xx: jnp.interp(xx, jnp.asarray(xp), jnp.asarray(fp))))(jnp.asarray(x))
    inside = np.all(np.abs(x[:, None] - xp[None, :]) > 1e-6, axis=1)  # away from the knots
    np.testing.assert_allclose(np.asarray(slope)[inside], np.asarray(grad)[inside], rtol=1e-4, atol=1e-5)


def test_evenly_spaced_lookup_matches_numpy_interp():
    """An evenly spaced table (an image line) finds its segment by one multiply: the value and
    slope of numpy's interpolation (float32 rounding: 1e-5 of values of order 1), also for a
    table stacked under vmap and just past either end."""
    rng = np.random.default_rng(4)
    xp = np.linspace(-3.0, 7.0, 200)
    fp = rng.normal(size=xp.size)
    x = np.concatenate([rng.uniform(-5.0, 9.0, 500), xp, [xp[0] - 1e-3, xp[-1] + 1e-3]])
    value, slope = aj.surfaces.interp(jnp.asarray(x), jnp.asarray(xp), jnp.asarray(fp), uniform=True)
    np.testing.assert_allclose(np.asarray(value), np.interp(x, xp, fp), rtol=1e-5, atol=1e-5)
    seg = np.clip(np.searchsorted(xp, x, side="right") - 1, 0, xp.size - 2)
    want = np.where((x >= xp[0]) & (x < xp[-1]), (fp[seg + 1] - fp[seg]) / (xp[seg + 1] - xp[seg]), 0.0)
    inside = np.all(np.abs(x[:, None] - xp[None, :]) > 1e-6, axis=1)  # at a knot either segment's slope is right
    np.testing.assert_allclose(np.asarray(slope)[inside], want[inside], rtol=1e-4, atol=1e-4)
    two = jax.vmap(lambda f: aj.surfaces.interp(jnp.asarray(x), jnp.asarray(xp), f, uniform=True)[0])(
        jnp.stack([jnp.asarray(fp), -jnp.asarray(fp)])
    )
    np.testing.assert_allclose(np.asarray(two[1]), -np.interp(x, xp, fp), rtol=1e-5, atol=1e-5)


def test_profiles_say_when_their_tables_are_evenly_spaced():
    x = np.linspace(0.0, 1e-6, 100)
    even = aj.profile(x, np.zeros_like(x))
    assert even.uniform
    assert not aj.profile(x[:20], np.zeros(20)).uniform  # a select chain's size: no need
    bent = x.copy()
    bent[50] += 0.1 * (x[1] - x[0])
    assert not aj.profile(bent, np.zeros_like(x)).uniform
    assert aj.surfaces.with_material(even, x, np.full_like(x, 1e9)).material_uniform
    # one flag for a stack: an uneven table among them takes every one by the binary search
    both = aj.surfaces.stack([even, aj.profile(bent, np.zeros_like(x))])
    assert not both.uniform and both.table_x.shape == (2, 100)
    assert aj.surfaces.stack([even, even]).uniform
