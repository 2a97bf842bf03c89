"""Fitting an APD curve: recovery of a synthetic modulus, the stated uncertainty's coverage, the
CSV's conventions and bad input, the CLI's exit statuses."""

import json

import jax
import numpy as np
import pytest

import afmjax as aj
from afmjax.apd import APDCurve, apd_runs, apd_sweep, read_apd_csv
from afmjax.fit import jump_points

# a cheap sweep: 8 heights through the repulsive regime of the tapping lever over a 1 GPa
# sample, 40 periods each (the last 10 observed) at 2 ns steps; the synthetic data are made by
# the same sweep, so its settling and step errors are the model's own, not a misfit
TRUTH = 1e9
SWEEP = dict(dt=2e-9, periods=40.0, window=10.0, mode="exact", impact="none")
HEIGHTS = np.linspace(50e-9, 30e-9, 8)
SIGMA_A, SIGMA_P = 0.05e-9, np.radians(0.2)


@pytest.fixture(scope="module")
def truth():
    p = aj.replace(aj.get_preset("tapping").params, E_sample=TRUTH)
    runs = apd_runs(p, **SWEEP)
    amp, ph = jax.jit(lambda q: apd_sweep(q, HEIGHTS, runs))(p)
    return p, np.asarray(amp, float), np.asarray(ph, float)


def _noisy(truth, seed):
    _, amp, ph = truth
    rng = np.random.default_rng(seed)
    return APDCurve(
        HEIGHTS, amp + SIGMA_A * rng.standard_normal(amp.size), ph + SIGMA_P * rng.standard_normal(ph.size), "approach"
    )


def _fit(truth, curve, **kw):
    p = aj.replace(truth[0], E_sample=2 * TRUTH)  # the start: twice the truth
    opts = dict(SWEEP, sigma_amplitude=SIGMA_A, sigma_phase=SIGMA_P) | kw
    return aj.fit_apd(curve, p, ("E_sample",), **opts)


def test_the_sweep_is_repulsive_and_continuous(truth):
    _, amp, ph = truth
    lag = -np.degrees(ph)
    assert np.all(np.diff(amp) < 0)  # the amplitude follows the base down
    assert np.all(lag < 90.0) and lag[-1] < 60.0  # below 90 degrees lag: the repulsive regime
    assert not jump_points(amp).any()


def test_a_synthetic_modulus_is_recovered_and_its_sigma_covers_the_truth(truth):
    # over 20 noise seeds the fitted E_sample is within its stated 1 sigma of the truth 55-80 % of
    # the time (a calibrated Gaussian: 68 %), and always within 3 sigma; the start is 2x off
    z = []
    for seed in range(20):
        r = _fit(truth, _noisy(truth, seed))
        assert r.converged
        z.append((r.values["E_sample"] - TRUTH) / r.sigma["E_sample"])
        assert r.sigma["E_sample"] < 0.05 * TRUTH  # the curve pins the modulus to a few percent
    z = np.asarray(z)
    assert np.all(np.abs(z) < 3.0)
    assert 0.55 <= np.mean(np.abs(z) < 1.0) <= 0.80, z


def test_the_noise_estimated_from_the_residuals_is_the_noise_added(truth):
    r = _fit(truth, _noisy(truth, 3), sigma_amplitude=None, sigma_phase=None)
    assert abs(r.values["E_sample"] - TRUTH) < 3 * r.sigma["E_sample"]
    # 8 points per block: the estimate of a standard deviation scatters by ~25 %
    assert 0.4 * SIGMA_A < r.sigma_amplitude < 2.0 * SIGMA_A
    assert 0.4 * SIGMA_P < r.sigma_phase < 2.0 * SIGMA_P


def test_no_point_is_swept_twice_and_every_sweep_is_counted(truth, monkeypatch):
    # the noise-estimated fit re-weights and polishes from the first pass's end: that point's
    # sweep is re-weighted on the host, not run again (a sweep of a long curve costs ~10 s)
    import afmjax.fit as fit_module

    calls = []
    real = fit_module._evaluate

    def counted(theta, *args, **kw):
        calls.append((np.asarray(theta).tobytes(), kw["free"]))
        return real(theta, *args, **kw)

    monkeypatch.setattr(fit_module, "_evaluate", counted)
    r = _fit(truth, _noisy(truth, 3), sigma_amplitude=None, sigma_phase=None)
    assert r.converged and len(calls) >= 2
    assert len(calls) == len(set(calls)) == r.jacobians


def test_the_weights_act_on_the_host_as_on_the_sweep():
    # one sweep's unweighted parts weighed twice give the residuals and Jacobian of each weighting:
    # rows scaled by 1 / sigma of their block, the left-out points' rows 0
    from afmjax.fit import _weighted

    rng = np.random.default_rng(0)
    ra, rp, jac = rng.standard_normal(5), rng.standard_normal(5), rng.standard_normal((10, 2))
    mask = np.array([True, True, False, True, True])
    jac[[2, 7]] = 0.0  # as the sweep gives them
    for w in ([2.0, 3.0], [1e9, 0.5]):
        r, J, *_ = _weighted((jac, ra, rp, ra, rp), mask, np.asarray(w))
        want = np.concatenate([np.where(mask, ra, 0) * w[0], np.where(mask, rp, 0) * w[1]])
        np.testing.assert_array_equal(r, want)
        np.testing.assert_array_equal(J, jac * np.repeat(w, 5)[:, None])


def test_points_next_to_a_jump_are_left_out():
    a = np.array([50.0, 49.5, 49.0, 48.5, 40.0, 39.5, 39.0, 38.5])
    assert jump_points(a).tolist() == [False, False, False, True, True, False, False, False]


def _write(path, rows, header="height_nm,amplitude_nm,phase_deg"):
    path.write_text(header + "\n" + "\n".join(",".join(f"{v:.9g}" for v in r) for r in rows) + "\n")
    return str(path)


def test_the_csv_conventions(tmp_path, truth):
    _, amp, ph = truth
    rows = np.column_stack([HEIGHTS * 1e9, amp * 1e9, -np.degrees(ph)])  # phase as lag
    # columns in any order, found by name
    path = _write(tmp_path / "c.csv", rows[:, [2, 0, 1]], header="phase_deg,height_nm,amplitude_nm")
    curve = read_apd_csv(path)
    assert curve.direction == "approach"
    np.testing.assert_allclose(curve.phase, ph, rtol=1e-7)  # lag read back into afmjax's convention
    np.testing.assert_allclose(curve.height, HEIGHTS, rtol=1e-7)
    assert np.allclose(read_apd_csv(path, phase="afmjax").phase, -ph)
    up = read_apd_csv(_write(tmp_path / "u.csv", rows[::-1]))  # rising heights: a retract
    assert up.direction == "retract"


@pytest.mark.parametrize(
    "header, scale, order, column",
    [
        ("height_nm,amplitude_nm", 1.0, 1, "phase_deg"),  # a missing column
        ("height_nm,amplitude_nm,phase_deg", 1e-9, 1, "height_nm"),  # metres given as nm
        ("height_nm,amplitude_nm,phase_deg", 1.0, 0, "height_nm"),  # heights not monotonic
    ],
)
def test_a_bad_csv_names_the_column(tmp_path, capsys, header, scale, order, column):
    from tuning.cli import main

    h = np.array([50.0, 45.0, 40.0, 35.0]) if order else np.array([50.0, 40.0, 45.0, 35.0])
    rows = np.column_stack([h * scale, h * 0.9 * scale, np.full(4, 80.0)])[:, : len(header.split(","))]
    path = _write(tmp_path / "bad.csv", rows, header)
    assert main(["fit", "apd", path]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and column in err[0]


def test_the_cli_fits_and_says_when_it_did_not_converge(tmp_path, capsys, truth):
    from tuning.cli import main

    c = _noisy(truth, 1)
    rows = np.column_stack([c.height * 1e9, c.amplitude * 1e9, -np.degrees(c.phase)])
    path = _write(tmp_path / "c.csv", rows)
    args = ["fit", "apd", path, "--set", f"E_sample={2 * TRUTH}", "--dt-ns", "2", "--periods", "40", "--window", "10"]
    args += ["--sigma-nm", "0.05", "--sigma-deg", "0.2", "--json"]
    assert main([*args, "--plot", str(tmp_path / "fit.png")]) == 0
    out = json.loads(capsys.readouterr().out)
    e = out["parameters"]["E_sample"]
    assert abs(e["value"] - TRUTH) < 3 * e["sigma"] and out["converged"]
    assert len(out["residuals"]["amplitude_nm"]) == 8 and out["left_out_near_jumps_nm"] == []
    assert (tmp_path / "fit.png").stat().st_size > 0
    # one iteration from 2x off cannot converge: exit 3, the best point still reported
    assert main([*args, "--max-steps", "1"]) == 3
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert not out["converged"] and out["parameters"]["E_sample"]["value"] > 0
    assert "did not converge" in captured.err


def test_adequacy_passes_white_noise_and_flags_structured_residuals():
    from afmjax.fit import ADEQUACY_Z, adequacy

    rng = np.random.default_rng(11)
    sa, sp, n = 0.1e-9, np.radians(0.3), 100
    # each test rejects at one-sided p = 5e-4, three tests: ~0.15 % of white-noise fits are flagged;
    # over 400 draws more than 2 % flagged would be a miscalibrated test (binomial: P < 1e-6)
    flagged = [
        not adequacy(sa * rng.standard_normal(n), sp * rng.standard_normal(n), sa, sp, 2, noise_given=True)["adequate"]
        for _ in range(400)
    ]
    assert np.mean(flagged) < 0.02
    white_a, white_p = sa * rng.standard_normal(n), sp * rng.standard_normal(n)
    # a smooth misfit of amplitude 2 sigma (power 2 sigma^2 against the noise's sigma^2): lag-1
    # correlation ~2/3, z ~ 6.7 at n = 100 (the stalled (E, Q, f) fit of docs/fit.md had 0.5)
    smooth = 2 * sp * np.sin(np.linspace(0, 3 * np.pi, n))
    q = adequacy(white_a, white_p + smooth, sa, sp, 2, noise_given=False)
    assert not q["adequate"] and q["serial_z"]["phase"] > ADEQUACY_Z and q["chi2_z"] is None
    assert "phase residuals correlated" in q["reasons"][0]
    # residuals 1.5x the stated noise, white: only the chi-square can tell, and only if the noise is given
    q = adequacy(1.5 * white_a, 1.5 * white_p, sa, sp, 2, noise_given=True)
    assert not q["adequate"] and q["chi2_z"] > ADEQUACY_Z and q["serial_z"]["amplitude"] < ADEQUACY_Z
    assert adequacy(1.5 * white_a, 1.5 * white_p, sa, sp, 2, noise_given=False)["adequate"]


def test_a_model_that_misses_the_curve_is_not_called_converged(tmp_path, capsys, truth):
    # the curve of a lever with Q 130 fitted by E_sample alone on a Q 100 lever: the stationary point
    # is found, but its chi-square is far over what the given noise allows; exit 3, best point kept
    from tuning.cli import main

    p = aj.replace(truth[0], Q=np.array([130.0]))
    amp, ph = (np.asarray(x, float) for x in jax.jit(lambda q: apd_sweep(q, HEIGHTS, apd_runs(p, **SWEEP)))(p))
    rng = np.random.default_rng(5)
    rows = np.column_stack(
        [
            HEIGHTS * 1e9,
            (amp + SIGMA_A * rng.standard_normal(8)) * 1e9,
            -np.degrees(ph + SIGMA_P * rng.standard_normal(8)),
        ]
    )
    path = _write(tmp_path / "q130.csv", rows)
    args = ["fit", "apd", path, "--set", f"E_sample={2 * TRUTH}", "--dt-ns", "2", "--periods", "40", "--window", "10"]
    args += ["--sigma-nm", "0.05", "--sigma-deg", "0.2", "--json", "--starts", "2"]
    assert main(args) == 3
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert out["stationary"] and not out["adequate"] and not out["converged"] and out["starts"] == 2
    assert out["quality"]["chi2_z"] > 3.29 and out["parameters"]["E_sample"]["value"] > 0
    assert "residuals are not the noise" in captured.err and "chi2/dof" in captured.err


def test_further_starts_lie_along_the_least_determined_axis_best_first():
    # a fit pinned 100x better along (1, 1) than along (1, -1): the candidates lie on the loose
    # axis, at a third, two thirds and all of log 3 either way, the cheapest first
    from afmjax.fit import SCREEN_STEPS, _candidates

    u, v = np.array([1.0, 1.0]) / np.sqrt(2), np.array([1.0, -1.0]) / np.sqrt(2)
    J = np.stack([100 * u, v])  # J^T J has eigenvalues 1e4 (along u) and 1 (along v)
    best = {"J": J, "theta": np.zeros(2)}
    target = -0.5 * v  # the cost's own minimum, on the loose axis

    def evaluate(theta, weights, jacobian=False):
        return (np.asarray(theta) - target,)

    counter = {"evaluations": 0}
    out = _candidates(best, np.full(2, -5.0), np.full(2, 5.0), evaluate, np.ones(2), counter)
    assert counter["evaluations"] == 2 * len(SCREEN_STEPS) == len(out)
    distances = sorted(np.round([abs(c @ v) for c in out], 12))
    assert np.allclose(np.abs([c @ u for c in out]), 0, atol=1e-12)  # none off the loose axis
    assert np.allclose(distances[::2], SCREEN_STEPS) and np.allclose(distances[1::2], SCREEN_STEPS)
    costs = [float(np.sum((c - target) ** 2)) for c in out]
    assert costs == sorted(costs) and out[0] @ v < 0  # the nearest to the minimum first


def test_determined_holds_what_the_jacobian_does_not_pin():
    from afmjax.fit import UNDETERMINED_LOG, determined

    rng = np.random.default_rng(2)
    pinned = rng.standard_normal((40, 1)) * 10.0  # sigma ~0.016 in log space
    # a column of zeros: the residuals do not move with that value at all
    free, dropped = determined(np.hstack([pinned, np.zeros((40, 1))]), np.ones(2, bool))
    assert free.tolist() == [True, False] and np.isinf(dropped[1])
    # two values that trade exactly (equal columns): one is held, the other then pinned
    free, dropped = determined(np.hstack([pinned, pinned]), np.ones(2, bool))
    assert free.sum() == 1 and len(dropped) == 1
    # weakly but still determined: a 1-sigma of a factor 5 is kept, one of a factor 20 is held
    for factor, kept in ((5.0, True), (20.0, False)):
        column = np.zeros((40, 1))
        column[0] = 1.0 / np.log(factor)  # J^T J = 1 / sigma^2
        free, _ = determined(np.hstack([pinned, column]), np.ones(2, bool))
        assert free[1] == kept and (np.log(factor) > UNDETERMINED_LOG) != kept


def test_a_field_the_curve_does_not_feel_is_held_and_reported(truth):
    # with the contact resolved the impact law's restitution does not act: its Jacobian column is
    # zero; it is held at its start, the modulus fitted as alone, and the fit still converges
    c = _noisy(truth, 2)
    p = aj.replace(truth[0], E_sample=2 * TRUTH, restitution=0.5)
    opts = dict(SWEEP, sigma_amplitude=SIGMA_A, sigma_phase=SIGMA_P)
    r = aj.fit_apd(c, p, ("E_sample", "restitution"), **opts)
    alone = _fit(truth, c)
    assert r.converged and list(r.undetermined) == ["restitution"]
    assert r.values["restitution"] == pytest.approx(0.5) and np.isnan(r.sigma["restitution"])
    assert r.values["E_sample"] == pytest.approx(alone.values["E_sample"], rel=1e-4)
    assert r.sigma["E_sample"] == pytest.approx(alone.sigma["E_sample"], rel=1e-3)


def test_a_misfit_the_starts_agree_on_is_reported_not_failed(tmp_path, capsys, truth):
    # a Q 110 lever's curve (noise a fifth of the other tests') fitted on a Q 100 lever, the noise
    # estimated: the residuals are smooth (the missing Q shift), both starts stop at one point, so
    # the fit succeeds with a warning naming the misfit and sigmas inflated for the correlated
    # residuals (at the full noise the same misfit hides in it: an adequate fit)
    from tuning.cli import main

    heights = np.linspace(50e-9, 30e-9, 20)
    p = aj.replace(truth[0], Q=np.array([110.0]))
    amp, ph = (np.asarray(x, float) for x in jax.jit(lambda q: apd_sweep(q, heights, apd_runs(p, **SWEEP)))(p))
    rng = np.random.default_rng(4)
    sa, sp = 0.2 * SIGMA_A, 0.2 * SIGMA_P
    noisy_a = (amp + sa * rng.standard_normal(heights.size)) * 1e9
    rows = np.column_stack([heights * 1e9, noisy_a, -np.degrees(ph + sp * rng.standard_normal(heights.size))])
    path = _write(tmp_path / "q110.csv", rows)
    args = ["fit", "apd", path, "--set", f"E_sample={2 * TRUTH}", "--dt-ns", "2", "--periods", "40", "--window", "10"]
    assert main([*args, "--json", "--starts", "3"]) == 0
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    m = out["misfit"]
    assert out["converged"] and not out["adequate"] and out["starts"] == 2  # the second start agreed
    assert m["serial_r"] > 0.5 and m["inflation"] > 1.5 and m["effective_points"] < m["points"]
    assert "misses the curve by" in captured.err and "inflated" in captured.err
