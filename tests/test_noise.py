"""Thermal force and detector noise: equipartition, float32 against float64, streams and keys,
the noise-off path unchanged, both observations seeing one noise history, gradients with the
noise held fixed, and the thermal tune's spectrum fit."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import afmjax as aj
from afmjax import noise
from afmjax.model import BOLTZMANN
from afmjax.reductions import Acc
from afmjax.thermal import Spectrum, equipartition, fit_modes, thermal_spectrum

T = 300.0


def _low_q_bimodal():
    # thesis-bimodal's two modes with Q 20 and 40: the same physics, amplitude correlation times
    # of 0.13 ms and 0.04 ms instead of 1.7 ms, so that a short test averages many of them
    p = aj.get_preset("thesis-bimodal").params
    return aj.replace(p, Q=np.array([20.0, 40.0]))


@pytest.fixture(scope="module")
def equi32():
    return equipartition(_low_q_bimodal(), temperature=T, periods=400, trajectories=64, seed=1)


def test_equipartition_on_each_mode(equi32):
    # <z_i^2> = k_B T / k_i for every mode. The statistical error, from the 64 trajectories'
    # spread, is ~1.5 % (mode 0) and ~1 % (mode 1); the scheme's own error at 128 steps per
    # period of mode 1 is ~(w dt)^2 / 4 = 6e-4: the bound is 4 standard errors
    e = equi32
    ratio, se = e.variance / e.expected, e.variance_se / e.expected
    assert np.all(se < 0.03)
    assert np.all(np.abs(ratio - 1.0) < 4.0 * se), (ratio, se)


def test_float32_and_float64_agree_in_distribution(equi32):
    e64 = equipartition(_low_q_bimodal(), temperature=T, periods=400, trajectories=64, seed=2, x64=True)
    # independent draws (the normals of each precision differ): the difference of the means is
    # bounded by 4 combined standard errors
    diff = np.abs(e64.variance - equi32.variance)
    assert np.all(diff < 4.0 * np.hypot(e64.variance_se, equi32.variance_se)), (e64.variance, equi32.variance)


def _noisy_run(p, **kw):
    opts = dict(dt=2e-9, periods=4, window=4, impact="reset", start="free", records=16)
    opts.update(kw)
    return aj.make_run(p, **opts)


def test_noise_off_is_the_noiseless_run():
    # temperature 0 with the thermal source compiled: every draw is multiplied by 0, so the
    # trajectory is bit-identical to the run without noise (and so is a key with no noise)
    p = aj.replace(aj.get_preset("thesis-single").params, base=44e-9)
    quiet = aj.simulate(p, aj.flat(0.0), _noisy_run(p))
    keyed = aj.simulate(p, aj.flat(0.0), _noisy_run(p, noise=("thermal",)), key=jax.random.key(3))
    np.testing.assert_array_equal(np.asarray(keyed.state), np.asarray(quiet.state))
    for a, b in zip(keyed.trace, quiet.trace, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert _noisy_run(p).noise == ()


def test_keys_streams_and_checks():
    p = aj.replace(aj.get_preset("thesis-single").params, base=44e-9, temperature=T)
    run = _noisy_run(p)
    assert run.noise == ("thermal",)
    with pytest.raises(aj.ParameterError, match="key"):
        aj.simulate(p, aj.flat(0.0), run)
    with pytest.raises(aj.ParameterError, match="noise"):
        aj.simulate(p, aj.flat(0.0), _noisy_run(aj.replace(p, temperature=0.0)), key=jax.random.key(0))
    with pytest.raises(aj.ParameterError, match="temperature"):
        aj.validate_params(aj.replace(p, temperature=-1.0))
    with pytest.raises(aj.ParameterError, match="noise"):
        aj.make_run(p, dt=2e-9, periods=1, noise=("shot",))
    keys = jax.random.split(jax.random.key(0), 3)
    keys = jnp.concatenate([keys, keys[:1]])
    z = jax.vmap(lambda k: aj.simulate(p, aj.flat(0.0), run, key=k).trace.deflection)(keys)
    z = np.asarray(z)
    np.testing.assert_array_equal(z[3], z[0])  # one key, one history
    assert not np.array_equal(z[1], z[0]) and not np.array_equal(z[2], z[1])


@pytest.fixture(scope="module")
def loop_case():
    import tuning

    prep = tuning.prepare(tuning.make_problem(periods=20.0, warm_periods=200.0))
    params = aj.replace(prep.params, temperature=T, detector_noise=50e-15)
    control = dataclasses.replace(prep.control, kp=14.1, ki=6.6e4)
    return prep, params, control


def test_both_observations_see_one_noise_history(loop_case):
    prep, params, control = loop_case
    runs = {o: dataclasses.replace(prep.run, observe=o, noise=("thermal", "detector")) for o in aj.run.OBSERVE}
    surface = jax.tree.map(lambda a: a[2], prep.surfaces)  # the square wave: impacts and motion
    key = jax.random.key(7)
    res = {
        o: aj.simulate(params, surface, r, initial=prep.initial[2], control=control, key=key) for o, r in runs.items()
    }
    np.testing.assert_array_equal(np.asarray(res["full"].state), np.asarray(res["loop"].state))
    for a, b in zip(res["full"].trace[:5], res["loop"].trace[:5], strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    noiseless = aj.simulate(prep.params, surface, prep.run, initial=prep.initial[2], control=control)
    assert not np.array_equal(np.asarray(noiseless.state), np.asarray(res["loop"].state))


def test_detector_noise_reaches_the_loop_not_the_motion(loop_case):
    prep, params, control = loop_case
    # zero gains hold the base: the estimate reads the noisy deflection, the cantilever's motion
    # does not see the detector at all
    still = dataclasses.replace(control, kp=0.0, ki=0.0)
    only_detector = aj.replace(params, temperature=0.0)
    run = dataclasses.replace(prep.run, observe="full", noise=("detector",))
    surface = jax.tree.map(lambda a: a[0], prep.surfaces)
    key = jax.random.key(5)
    quiet = aj.simulate(prep.params, surface, run, initial=prep.initial[0], control=still, key=key)
    noisy = aj.simulate(only_detector, surface, run, initial=prep.initial[0], control=still, key=key)
    np.testing.assert_array_equal(np.asarray(noisy.trace.deflection), np.asarray(quiet.trace.deflection))
    assert not np.array_equal(np.asarray(noisy.trace.estimate), np.asarray(quiet.trace.estimate))


def test_gradient_with_the_noise_fixed():
    # common random numbers: with the key held, the mean deflection of a thermally driven run in
    # DMT contact (the force law alone, impact 'none') is a smooth function of Q; reverse mode
    # against a central difference in float64 (truncation ~h^2, measured agreement ~1e-6). The stiff
    # smooth penalty would make the orbit's dependence on Q too sensitive for a difference step of
    # 1e-3 (measured: agreement only below h ~ 1e-5), which tests the orbit, not the gradient
    p = aj.replace(aj.get_preset("thesis-single").params, base=44e-9, temperature=T)
    run = aj.make_run(p, dt=2e-9, periods=3, window=3, impact="none", start="free", x64=True, records=4)
    A = Acc(1, 1)
    key = jax.random.key(11)

    def f(q):
        acc = aj.simulate(aj.replace(p, Q=jnp.atleast_1d(q)), aj.flat(0.0), run, key=key).acc
        return acc[A.index("sum_z")] / acc[A.index("count")]

    q0, h = 100.0, 1e-3
    g = float(jax.grad(f)(q0))
    fd = (float(f(q0 + h)) - float(f(q0 - h))) / (2 * h)
    assert math.isfinite(g)
    assert g == pytest.approx(fd, rel=1e-5, abs=1e-12)


def _sho(f, f0, Q, P0):
    return P0 * f0**4 / ((f0**2 - f**2) ** 2 + (f * f0 / Q) ** 2)


def test_spectrum_fit_recovers_a_known_oscillator():
    # no simulation: a synthetic Welch average (a chi-square with 2K degrees of freedom around a
    # damped oscillator's spectrum plus a floor); the fit must return f0, Q and the area within a
    # few of their statistical errors (K = 400: ~5e-5 on f0 and ~1 % on Q and the area, measured
    # over seeds)
    f0, Q, P0, floor = 300e3, 150.0, 1e-26, 1e-30
    f = np.arange(0, 1.2e6, 100.0)
    K = 400
    rng = np.random.default_rng(0)
    psd = (_sho(f, f0, Q, P0) + floor) * rng.chisquare(2 * K, f.size) / (2 * K)
    p = aj.replace(aj.get_preset("tapping").params, f=np.array([f0 * 1.001]), Q=np.array([Q * 0.9]))
    fit = fit_modes(Spectrum(f, psd, K, 2.4e6, T), p)[0]
    assert fit.frequency_hz == pytest.approx(f0, rel=3e-4)
    assert fit.quality_factor == pytest.approx(Q, rel=0.04)
    area = math.pi * P0 * f0 * Q / 2
    assert fit.variance_nm2 * 1e-18 == pytest.approx(area, rel=0.04)
    assert fit.stiffness_n_m == pytest.approx(BOLTZMANN * T / area, rel=0.04)


def test_thermal_tune_fits_the_cantilever():
    # tapping: 32 trajectories x 16 segments = 512 Welch segments; the fits' scatter over seeds
    # was measured at ~1 % on Q and k for 512 segments (0.5 % at 2048): bound 4 %. The frequency
    # carries the scheme's dispersion, (w dt)^2 / 24 = 1e-4 at 128 steps per period: bound 1e-3
    p = aj.get_preset("tapping").params
    spectrum = thermal_spectrum(p, temperature=T, segments=16, trajectories=32, batch=32, seed=4)
    fit = fit_modes(spectrum, p)[0]
    assert fit.frequency_hz == pytest.approx(float(p.f[0]), rel=1e-3)
    assert fit.quality_factor == pytest.approx(float(p.Q[0]), rel=0.04)
    assert fit.stiffness_n_m == pytest.approx(float(p.k[0]), rel=0.04)


def test_thermal_replicas(loop_case):
    import tuning
    from tuning.problem import replicate

    prep = loop_case[0]
    judge = replicate(prep, 2, noise="thermal")
    select = replicate(prep, 2, offset=2, noise="thermal")
    assert judge.run.noise == ("thermal",) and judge.params.temperature == 300.0 and judge.keys.shape == (6, 2)
    # every replica starts from the one engaged state; the streams differ per surface and replica
    np.testing.assert_array_equal(np.asarray(judge.initial[0]), np.asarray(judge.initial[1]))
    assert len({tuple(k) for k in judge.keys} | {tuple(k) for k in select.keys}) == 12
    control = dataclasses.replace(prep.control, kp=14.1, ki=6.6e4)
    m1, se = tuning.surface_metrics(judge, control, spread=True)
    m2 = tuning.surface_metrics(judge, control)
    np.testing.assert_array_equal(np.asarray(m1), np.asarray(m2))  # common random numbers
    assert np.all(np.isfinite(np.asarray(m1))) and np.all(np.asarray(se)[:, 0] > 0)
    m3 = tuning.surface_metrics(select, control)
    assert not np.array_equal(np.asarray(m3), np.asarray(m1))
    # back to offsets: the noise goes, the engaged state is the same
    back = replicate(judge, 2, noise="offset")
    assert back.keys is None and back.run.noise == () and back.params.temperature == 0.0
    with pytest.raises(aj.ParameterError, match="replica noise"):
        replicate(prep, 2, noise="shot")


def test_noise_hold_choice_and_draws():
    # the hold is the longest divisor of a record whose sinc^2 loss at the fastest mode stays
    # under HOLD_LOSS; at 300 kHz and 8 ns: h <= sqrt(3e-3) / (pi 3e5) = 58 ns, so 4 of 256 steps
    from afmjax.run import HOLD_LOSS, choose_noise_hold

    assert choose_noise_hold(3e5, 8e-9, 256) == 4
    assert choose_noise_hold(3e5, 8e-9, 6) == 6
    assert choose_noise_hold(3e5, 8e-9, 5) == 5
    assert choose_noise_hold(3e5, 8e-9, 1) == 1
    assert choose_noise_hold(2e6, 8e-9, 256) == 1
    for f, dt, rows in ((3e5, 8e-9, 256), (7e4, 8e-9, 256), (1.9e6, 1e-9, 64)):
        h = choose_noise_hold(f, dt, rows) * dt
        assert rows % round(h / dt) == 0
        assert 1.0 - np.sinc(f * h) ** 2 <= HOLD_LOSS  # np.sinc(x) = sin(pi x) / (pi x)
    p = aj.get_preset("tapping").params
    assert aj.make_run(p, dt=8e-9, periods=600, records=1000).noise_hold == 4
    with pytest.raises(aj.ParameterError, match="noise_hold"):
        aj.make_run(p, dt=8e-9, periods=600, records=1000, noise_hold=3)
    # a draw every `hold` steps, of variance 1 / hold: the density of one normal per step
    ids = noise.channels(1, True, True)
    z = noise.draws(jax.random.key(0), 0, 4096 * 4, ids, jnp.float32, hold=4)
    assert len(z) == 3 and all(a.shape == (4096,) for a in z)
    var = np.var(np.stack([np.asarray(a) for a in z]), axis=1)
    assert np.all(np.abs(var * 4 - 1.0) < 5 * math.sqrt(2 / 4096)), var  # 5 sigma of a variance
    held = np.asarray(noise.per_step(z, 4096 * 4, 4)[0]).reshape(-1, 4)
    np.testing.assert_array_equal(held, np.broadcast_to(held[:, :1], held.shape))
    # a step reads its draw by its index from the draws' first step: the same as per_step's
    steps = jnp.arange(0, 64)
    picked = jax.vmap(lambda s: noise.at_step(z, s, 4)[1])(steps)
    np.testing.assert_array_equal(np.asarray(picked), np.asarray(noise.per_step(z, 64, 4)[1]))
    # a later block from a later first step is the continuation of the same stream
    later = noise.draws(jax.random.key(0), 1024, 512, ids, jnp.float32, hold=4)
    np.testing.assert_array_equal(np.asarray(later[2]), np.asarray(z[2][256:384]))


def test_threefry_is_jax_threefry():
    # the generator the draws use is Threefry-2x32-20 word for word (jax.random's own primitive)
    import jax.extend.random as jr

    key = jnp.array([0x13198A2E, 0x03707344], jnp.uint32)
    counts = jnp.arange(64, dtype=jnp.uint32)
    ref = np.asarray(jr.threefry_2x32(key, counts))
    a, b = noise.threefry2x32(key[0], key[1], counts[:32], counts[32:])
    np.testing.assert_array_equal(np.concatenate([np.asarray(a), np.asarray(b)]), ref)


def test_normal_draws_are_standard_normal():
    # 2^18 draws per channel: mean within 5 standard errors of 0, variance within 5 of 1, the
    # fourth moment within 5 of 3 (a Gaussian's; a uniform's is 1.8), channels uncorrelated
    n = 1 << 18
    ids = noise.channels(2, True, True)
    z = np.stack([np.asarray(a, np.float64) for a in noise.draws(jax.random.key(7), 0, n, ids, jnp.float32)])
    assert np.all(np.abs(z.mean(axis=1)) < 5 / math.sqrt(n))
    assert np.all(np.abs(z.var(axis=1) - 1) < 5 * math.sqrt(2 / n))
    assert np.all(np.abs((z**4).mean(axis=1) - 3) < 5 * math.sqrt(96 / n))
    c = np.corrcoef(z)
    assert np.all(np.abs(c[np.triu_indices(4, 1)]) < 5 / math.sqrt(n))
    # symmetric uniforms, none at +-1: the tails end at ~5.3 sigma, finite
    assert np.all(np.isfinite(z)) and 4.0 < np.max(np.abs(z)) < 5.5
    # a channel's stream does not depend on the others drawn, and streams of two keys differ
    alone = noise.draws(jax.random.key(7), 0, n, (noise.DETECTOR_READ,), jnp.float32)[0]
    np.testing.assert_array_equal(np.asarray(alone), z[2].astype(np.float32))
    other = np.asarray(noise.draws(jax.random.key(8), 0, n, ids, jnp.float32)[0])
    assert abs(np.corrcoef(other, z[0])[0, 1]) < 5 / math.sqrt(n)


def test_equipartition_with_the_noise_held():
    # a 300 kHz lever (Q lowered to 20 to average many correlation times) at the tuning's 8 ns
    # steps, where the draws are held over 4 steps: <z^2> = k_B T / k within 4 standard errors
    # (the hold's own loss at resonance, (pi f h)^2 / 3 = 3e-4, is far below them)
    p = aj.replace(aj.get_preset("tapping").params, Q=np.array([20.0]))
    e = equipartition(p, temperature=T, periods=400, trajectories=64, seed=3, dt=8e-9)
    assert aj.make_run(aj.thermal.free_cantilever(p, T), dt=8e-9, periods=400, records=1).noise_hold == 4
    ratio, se = e.variance / e.expected, e.variance_se / e.expected
    assert np.all(se < 0.03)
    assert np.all(np.abs(ratio - 1.0) < 4.0 * se), (ratio, se)
