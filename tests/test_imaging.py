"""Raster images of known samples, and bimodal AFM's material channel."""

import numpy as np
import pytest

import afmjax as aj
from afmjax.imaging import sample, sample_names, scan_image
from afmjax.loop import make_control

DT = 8e-9  # tapping at 8 ns: amplitude within 1e-5 and phase within 0.002 deg of 1 ns (measured)


@pytest.fixture(scope="module")
def grating_images():
    p = aj.get_preset("tapping").params
    # Ki = 5e3 /s against the 112 us amplitude time constant: Ki tau = 0.56, a damped loop
    # (2e4 rings for ~20 nm after each 5 nm edge)
    control, spec = make_control("pi", ki=5e3, setpoint=0.9, estimator="lockin", lockin_bandwidth=20e3)
    smp = sample("grating", 0.25e-6)
    return {
        v: scan_image(
            p, smp, control, spec, dt=DT, scan_speed=v * 1e-6, lines=2, pixels=16, warm_periods=800, order="independent"
        )
        for v in (10.0, 40.0)
    }


def test_slow_image_reconstructs_the_grating(grating_images):
    im = grating_images[10.0]
    assert im.topography.shape == (2, 16) and im.truth.shape == (2, 16)
    # the pixel truth averages the sample under the tip: 5 nm lines, 0 nm gaps, edges between
    assert im.truth.max() == pytest.approx(5.0, abs=1e-3) and im.truth.min() == pytest.approx(0.0, abs=1e-3)
    # measured 0.013: brief losses after the falling edges, seen by the records of <= 4096 steps
    # (~12 per pixel); a quarter-pixel record, read 4 times a pixel, had missed them
    assert im.probe_loss_fraction < 0.03
    # measured 0.45 nm: the loop's lag at the edges (a loop time of ~0.3 ms at 10 um/s is 3 nm
    # of travel, a fifth of a 16 nm pixel); at 40 um/s 1.63 nm
    assert im.topography_rmse_nm < 1.0
    # the height contrast comes back: mean of the line pixels minus mean of the gap pixels
    lines, gaps = im.truth > 4.9, im.truth < 0.1
    assert im.topography[lines].mean() - im.topography[gaps].mean() == pytest.approx(5.0, abs=0.5)


def test_image_error_grows_with_scan_speed(grating_images):
    slow, fast = grating_images[10.0], grating_images[40.0]
    assert fast.topography_rmse_nm > 2.0 * slow.topography_rmse_nm
    assert np.abs(fast.error).mean() > 2.0 * np.abs(slow.error).mean()


def test_shipped_samples_and_bad_names():
    for name in sample_names():
        smp = sample(name, 1e-6)
        x = np.linspace(0, 1e-6, 64)
        h = smp.height(x, np.full_like(x, 0.3e-6))
        assert h.shape == x.shape and np.all(np.isfinite(h)) and np.ptp(h) < 10e-9
    assert np.ptp(sample("spheres").height(np.array([0.25e-6, 0.0]), np.array([0.3e-6, 0.0]))) == pytest.approx(8e-9)
    with pytest.raises(aj.ParameterError, match="sample"):
        sample("moon")


def test_bimodal_loop_holds_mode_1_while_mode_2_phase_reads_the_modulus():
    # thesis-bimodal over a flat whose modulus drops from the preset's 165 GPa to 3 GPa halfway.
    # The loop holds mode 1's lock-in amplitude at A_r = 9 nm; it must be slower than mode 1's
    # amplitude time constant 2Q/w = 1.66 ms (faster gains overshoot into probe loss), hence Ki = 400.
    p = aj.replace(aj.get_preset("thesis-bimodal").params, base=12e-9)
    control, spec = make_control("pi", ki=400, setpoint=0.9, estimator="lockin", lockin_bandwidth=5e3)
    kw = dict(dt=1e-8, window=20, impact="none", loop=spec, chunk=8000)  # a trace record: 4 periods
    warm_run = aj.make_run(p, periods=1500, start="free", records=1, **kw)
    warm = aj.simulate(p, aj.flat(0.0), warm_run, control=control)
    periods = 1600
    v = 1e-6 / (periods / p.drive_frequency[0])
    x = np.array([0.0, 0.5e-6, 0.5e-6 + 1e-9, 1e-6])
    surface = aj.with_material(aj.flat(0.0, scan_speed=v), x, np.array([p.E_sample, p.E_sample, 3e9, 3e9]))
    run = aj.make_run(p, periods=periods, records=periods // 4, **kw)
    result = aj.simulate(p, surface, run, control=control, initial=warm.state)
    amp, phase = (np.asarray(a, dtype=float) for a in aj.record_tones(result, p))
    n = len(amp)
    # the last 300 periods on each material: 75 records, ~6 cycles of the slow beat between the
    # incommensurate modes (f2/f1 = 6.26) that modulates the records' mode-2 phase by +-10 deg
    stiff, soft = slice(n // 2 - 75, n // 2), slice(n - 75, n)
    for part in (stiff, soft):
        assert amp[part, 0].mean() == pytest.approx(9.0, rel=1e-2)
    # measured -50.0 deg (165 GPa) and -41.7 deg (3 GPa; 10 GPa gave -47.8, 50 GPa -49.9: monotone);
    # the test asks for a change well beyond the ~1 deg standard error that the beat leaves on
    # each mean
    shift = np.degrees(phase[soft, 1]).mean() - np.degrees(phase[stiff, 1]).mean()
    assert abs(shift) > 5.0


def test_scan_images_of_several_keys_are_each_keys_own_image():
    # the noise's replicas at once (vmapped, spread over the devices): image k must be the one
    # scan_image draws on key k, bit for bit (each trajectory's arithmetic is elementwise)
    import jax

    from afmjax.imaging import scan_images

    tapping = aj.get_preset("tapping")
    params = aj.replace(tapping.params, base=tapping.base_height, temperature=300.0, detector_noise=100e-15)
    control, spec = make_control("pi", kp=2.3, ki=1.46e4, feedforward=True, ff_gain=0.5, ff_lead=3e-5, ff_bandwidth=2e4)
    opts = dict(dt=8e-9, scan_speed=100e-6, lines=2, pixels=8, warm_periods=200)
    smp = sample("grating", 0.1e-6)
    keys = [jax.random.key(k) for k in (0, 1, 2)]
    many = scan_images(params, smp, control, spec, keys=keys, **opts)
    assert len(many) == 3 and len({im.topography_rmse_nm for im in many}) == 3  # three noise histories
    for key, im in zip(keys, many, strict=True):
        one = scan_image(params, smp, control, spec, key=key, **opts)
        for field in ("topography", "error", "tone_phase_deg"):
            np.testing.assert_array_equal(getattr(im, field), getattr(one, field))
        assert (im.sample_aj_per_period, im.probe_loss_fraction) == (one.sample_aj_per_period, one.probe_loss_fraction)
    with pytest.raises(aj.ParameterError, match="keys"):
        scan_images(params, smp, control, spec, keys=[], **opts)
