"""The operating envelope: what the tuners select on besides the problem, and what they do not."""

import numpy as np
import pytest

import afmjax as aj
import tuning
from tuning.cli.options import parse_envelope
from tuning.compare import evaluate
from tuning.objective import objective
from tuning.problem import envelope_problem, held_out_problem, line_of, line_shift_of, prepare, replicate

PERIODS = 40.0


@pytest.fixture(scope="module")
def problem():
    return tuning.make_problem(
        lines=2, periods=PERIODS, warm_periods=300, surfaces=("flat", "square:4,0.02"), envelope=(1.5, 1.3)
    )


def test_the_envelope_is_validated():
    for bad in ((0.9, 1.0), (1.5,), (1.5, float("nan")), (1.5, "high")):
        with pytest.raises(aj.ParameterError, match="envelope"):
            tuning.make_problem(envelope=bad)
    assert tuning.make_problem(envelope=[2, 1]).envelope == (2, 1)  # a list from JSON


def test_the_corner_is_the_same_line_faster_over_higher_features(problem):
    corner = envelope_problem(problem)
    assert corner.scan_speed == pytest.approx(1.5 * problem.scan_speed)
    assert corner.periods == pytest.approx(problem.periods / 1.5)
    assert line_of(corner) == pytest.approx(line_of(problem))
    assert line_shift_of(corner) == pytest.approx(line_shift_of(problem))
    assert corner.envelope is None
    heights = [float(np.ptp(np.asarray(s.table_h))) for s in corner.surfaces]
    assert heights == pytest.approx([0.0, 1.3 * 4e-9], rel=1e-6)
    # the square wave's edges stay where they were along the line
    square = tuning.calibration.calibration_surface("square:4,0.02", line_of(problem), corner.scan_speed)
    np.testing.assert_allclose(np.asarray(corner.surfaces[1].table_x), np.asarray(square.table_x))


def test_the_held_out_conditions_lie_beyond_the_default_envelope():
    problem = tuning.make_problem(lines=2, envelope=tuning.ENVELOPE)
    held = held_out_problem(problem)
    speed, height = tuning.ENVELOPE
    assert held.envelope is None
    assert held.scan_speed / problem.scan_speed > speed
    assert held.surfaces[-1].startswith("square:") and float(held.surfaces[-1][7:].split(",")[0]) / 5.0 > height


def test_the_cli_default_envelope_is_on_over_lines_only():
    assert parse_envelope("auto", 4) == tuning.ENVELOPE
    assert parse_envelope("auto", 1) is None
    assert parse_envelope("off", 4) is None
    assert parse_envelope("2,1.5", 1) == (2.0, 1.5)
    for bad in ("2", "0.5,1", "fast,1"):
        with pytest.raises(aj.ParameterError, match="--envelope"):
            parse_envelope(bad, 4)


def test_replicas_of_the_problem_carry_replicas_of_its_corner(problem):
    prep = replicate(prepare(problem), 2, offset=3, noise="offset")
    assert prep.envelope is not None and prep.envelope.replicas == 2 and prep.envelope.replica_offset == 3
    assert prep.envelope.run.n_steps < prep.run.n_steps


def test_the_objective_is_the_mean_over_the_problem_and_its_corner(problem):
    prep = replicate(prepare(problem), 1, noise="offset")
    names, values = ("kp", "ki"), [3.0, 4e4]
    both = float(objective(prep, names, values))
    alone = float(objective(prep._replace(envelope=None), names, values))
    corner = float(objective(prep.envelope, names, values))
    assert both == pytest.approx(0.5 * (alone + corner), rel=1e-6)
    assert corner != pytest.approx(alone, rel=1e-3)  # another scan: the corner counts
    # each part divided by its scale (ZN-PI's objective there, set by `tuning.compare`)
    scaled = prep._replace(scale=2.0, envelope=prep.envelope._replace(scale=4.0))
    assert float(objective(scaled, names, values)) == pytest.approx(0.5 * (alone / 2.0 + corner / 4.0), rel=1e-6)


def test_judging_leaves_the_envelope_out(problem):
    # `tuning.compare.evaluate` judges the problem alone: the same numbers with the corner or without
    prep = replicate(prepare(problem), 1, noise="offset")
    gains = {"kp": 3.0, "ki": 4e4}
    a = evaluate(prep, gains).metrics
    b = evaluate(prep._replace(envelope=None), gains).metrics
    np.testing.assert_array_equal(a, b)


def test_the_grid_selects_on_the_mean_over_the_problem_and_its_corner(problem):
    prep = replicate(prepare(problem), 1, noise="offset")
    kw = dict(kp=(1.0, 5.0), ki=(1e4, 1e5), n=2, progress=False)
    both = tuning.baselines.grid_best(prep, **kw)["grid"]["objective"]
    alone = tuning.baselines.grid_best(prep._replace(envelope=None), **kw)["grid"]["objective"]
    corner = tuning.baselines.grid_best(prep.envelope, **kw)["grid"]["objective"]
    np.testing.assert_allclose(both, 0.5 * (alone + corner), rtol=1e-6)


def test_the_corner_is_charged_against_its_own_budget(problem):
    # a budget on the corner applies there, the problem's on the problem; without one the corner
    # takes the problem's. Budgets set to half of what this loop gives the sample at each, so
    # both are penalised and a mix-up of the two shows
    from tuning.objective import METRICS, Budget, combine, configured, surface_metrics

    prep = replicate(prepare(problem), 1, noise="offset")
    names, values = ("kp", "ki"), [3.0, 4e4]
    col = METRICS.index("dissipation_aJ_per_period")

    def metrics(p):
        return np.asarray(surface_metrics(*configured(p, names, np.asarray(values))))

    m0, m1 = metrics(prep), metrics(prep.envelope)
    b0, b1 = 0.5 * float(m0[:, col].max()), 0.25 * float(m1[:, col].max())
    own = prep._replace(budget=Budget(b0), envelope=prep.envelope._replace(budget=Budget(b1)))
    at_own, at_shared = float(combine(m1, budget=b1)), float(combine(m1, budget=b0))
    assert at_own > at_shared * (1 + 1e-2)  # the two budgets tell apart at the corner
    expected = 0.5 * (float(combine(m0, budget=b0)) + at_own)
    assert float(objective(own, names, values)) == pytest.approx(expected, rel=1e-5)
    shared = prep._replace(budget=Budget(b0))
    expected = 0.5 * (float(combine(m0, budget=b0)) + at_shared)
    assert float(objective(shared, names, values)) == pytest.approx(expected, rel=1e-5)
    kw = dict(kp=(3.0, 3.0 * 1.01), ki=(4e4, 4e4 * 1.01), n=2, progress=False)
    grid = tuning.baselines.grid_best(own, **kw)["grid"]["objective"]
    assert grid[0] == pytest.approx(float(objective(own, names, values)), rel=1e-4)


def test_the_corners_budget_is_zn_pis_own_there(problem):
    # derived from ZN-PI: its largest surface's dissipation at the corner, on the corner's judging
    # streams (the replicas' defaults); a bound the user gives holds at both
    from tuning.objective import METRICS

    opts = dict(methods=("zn",), replicas=2, progress=False, references=False, held_out=False)
    comp = tuning.compare(problem, **opts)
    gains = comp.results[0]["gains"]
    corner = replicate(prepare(envelope_problem(problem)), 2, noise="instrument", temperature=300.0)
    # the largest surface's mean, plus 2 standard errors of a mean over the 8 selecting runs
    col = METRICS.index("dissipation_aJ_per_period")
    judged = evaluate(corner, gains)
    worst = int(np.argmax(judged.metrics[:, col]))
    runs = np.asarray(judged.runs[worst, :, col], dtype=float)
    expected = runs.mean() + 2.0 * runs.std(ddof=1) / np.sqrt(8)
    assert runs.std() > 0 and comp.extra["budget_corner_aJ_per_period"] == pytest.approx(expected, rel=1e-5)
    assert comp.extra["budget_corner_aJ_per_period"] != pytest.approx(comp.extra["budget_aJ_per_period"], rel=1e-2)
    # the envelope's parts are ratios to ZN-PI's objective on each, under each part's budget
    from tuning.objective import Budget, combine

    on_problem = comp.extra["runs"]["zn"]  # ZN-PI's judged ISE per surface and run
    budget = Budget(comp.extra["budget_aJ_per_period"])
    problem_runs = evaluate(replicate(prepare(problem), 2, noise="instrument", temperature=300.0), gains)
    np.testing.assert_allclose(problem_runs.runs[:, :, 0], on_problem, rtol=1e-6)  # the same judging runs
    expected = [
        float(combine(problem_runs.metrics, budget=budget)),
        float(combine(judged.metrics, budget=Budget(comp.extra["budget_corner_aJ_per_period"]))),
    ]
    assert comp.extra["objective_scales"] == pytest.approx(expected, rel=1e-5)
    given = tuning.compare(problem, max_dissipation_aj=5.0, **opts).extra
    assert given["budget_aJ_per_period"] == given["budget_corner_aJ_per_period"] == 5.0
    assert len(given["objective_scales"]) == 2  # a bound given, the parts still ratios to ZN-PI's


def test_a_profile_on_an_offset_keeps_its_offset(tmp_path):
    path = tmp_path / "step.csv"
    np.savetxt(path, [[0.0, 20e-9], [1e-7, 20e-9], [1.01e-7, 24e-9], [1e-6, 24e-9]], delimiter=",")
    problem = tuning.make_problem(lines=2, periods=PERIODS, surfaces=(f"profile:{path}",), envelope=(1.5, 2.0))
    h = np.asarray(envelope_problem(problem).surfaces[0].table_h)
    assert h[0] == pytest.approx(20e-9) and h.max() == pytest.approx(28e-9)  # the 4 nm step doubled
