"""The final pick: a search's best points re-selected on fresh runs that neither selection nor
judging uses (`tuning.finalist`)."""

import numpy as np
import pytest

import afmjax as aj
import tuning
from tuning.finalist import final_pick, finalists, fresh_runs

PROBLEM = dict(surfaces=("flat",), periods=20.0, warm_periods=100.0)
NOISE = dict(noise="instrument", temperature=300.0, detector_noise=100e-15)


def test_the_finalists_are_the_best_distinct_points():
    a, b, c = {"kp": 1.0, "ki": 1e4}, {"kp": 2.0, "ki": 1e4}, {"kp": 3.0, "ki": 1e4}
    points = [(0.5, b), (0.2, a), (0.2 + 1e-9, {"kp": 1.0 + 1e-7, "ki": 1e4}), (np.nan, c), (0.9, c)]
    # the near-copy of a (1e-7 apart) and the non-finite value go; best first
    assert finalists([points], keep=6) == [(0.2, a), (0.5, b), (0.9, c)]
    assert finalists([points], keep=2) == [(0.2, a), (0.5, b)]
    assert finalists([[(np.inf, a)]]) == []
    # chains take turns: a chain whose every point is worse still has its best among the finalists
    d, e = {"kp": 4.0, "ki": 1e4}, {"kp": 5.0, "ki": 1e4}
    assert finalists([[(0.2, a), (0.5, b), (0.9, c)], [(2.0, d), (3.0, e)]], keep=3) == [(0.2, a), (2.0, d), (0.5, b)]
    # equal objectives keep their order (the grid's points that all lost the tip alike tie)
    assert finalists([[(0.5, b), (0.5, a), (0.5, c)]], keep=2) == [(0.5, b), (0.5, a)]
    # a point another chain has already given is not taken twice
    assert finalists([[(0.2, a)], [(0.3, dict(a)), (3.0, e)]], keep=3) == [(0.2, a), (3.0, e)]


@pytest.fixture(scope="module")
def runs():
    # a ramp: a sluggish integral lags it all run long (a flat surface does not tell loops apart)
    problem = tuning.make_problem(**(PROBLEM | {"surfaces": ("ramp",)}))
    exact = tuning.prepare(problem)
    select = tuning.replicate(exact, 2, offset=4, **NOISE)
    return exact, select, fresh_runs(select, 4, replicas=2, noise=NOISE)


def test_fresh_runs_lie_past_the_judging_and_selecting_streams(runs):
    exact, select, fresh = runs
    judge = tuning.replicate(exact, 4, **NOISE)
    assert fresh.replica_offset == 4 + 2 and fresh.replicas == 2 and fresh.noise == "instrument"
    seen = {tuple(k) for p in (judge, select) for k in np.asarray(p.keys)}
    assert not seen & {tuple(k) for k in np.asarray(fresh.keys)}


def test_the_final_pick_is_the_best_on_the_fresh_runs(runs):
    # the search's records claim the sluggish loop is best (selecting objective 0): on the fresh
    # runs it is what it is, and the loop that tracks wins
    _, _, fresh = runs
    slow, stiff = {"kp": 0.1, "ki": 1e3}, {"kp": 5.0, "ki": 4e4}
    gains, info = final_pick(fresh, [[(0.0, slow), (1.0, stiff)]], keep=4)
    assert gains == stiff and info["picked"] == 1 and info["final_replicas"] == 2
    scores = [row["fresh"] for row in info["finalists"]]
    assert [row["gains"] for row in info["finalists"]] == [slow, stiff] and scores[0] > 5 * scores[1]
    # each finalist's score is the objective on the fresh runs, evaluated alone (the batch and
    # its padding change float32 rounding only, measured 3e-5 here: the ramp's orbit does not
    # amplify it)
    for row in info["finalists"]:
        alone = float(tuning.objective(fresh, ("kp", "ki"), np.asarray(list(row["gains"].values()))))
        assert row["fresh"] == pytest.approx(alone, rel=1e-3)
    # one distinct point: nothing to choose, nothing run
    gains, info = final_pick(fresh, [[(1.0, stiff)], [(1.1, dict(stiff))]])
    assert gains == stiff and info["finalists"] == []
    with pytest.raises(aj.ParameterError, match="points"):
        final_pick(fresh, [[(np.nan, stiff)]])


def test_an_incumbent_the_search_cannot_beat_is_returned(runs):
    # the user's loop (here the stiff one) runs among the finalists in place of the search's
    # last; where every searched point is worse on the fresh runs, the pick is the incumbent
    _, _, fresh = runs
    slow, slower, stiff = {"kp": 0.1, "ki": 1e3}, {"kp": 0.1, "ki": 5e2}, {"kp": 5.0, "ki": 4e4}
    gains, info = final_pick(fresh, [[(0.0, slow), (0.1, slower)]], keep=2, incumbent=stiff)
    assert gains == stiff and info["incumbent"] == info["picked"] == 1
    assert [row["gains"] for row in info["finalists"]] == [slow, stiff] and info["finalists"][1]["selecting"] is None
    # a search that holds the incumbent already runs it once, where it stands
    gains, info = final_pick(fresh, [[(0.0, slow), (0.1, dict(stiff))]], keep=3, incumbent=stiff)
    assert gains == stiff and info["incumbent"] == 1 and len(info["finalists"]) == 2
    # and beaten, it is not the pick; with one finalist asked for, the search's best still runs
    for keep in (2, 1):
        gains, info = final_pick(fresh, [[(0.0, stiff), (0.1, slower)]], keep=keep, incumbent=slow)
        assert gains == stiff and info["incumbent"] == 1 and info["picked"] == 0
    with pytest.raises(aj.ParameterError, match="incumbent"):
        final_pick(fresh, [[(0.0, slow)]], incumbent={"kp": 1.0})


def test_the_grid_re_selects_its_best_points_in_a_comparison():
    problem = tuning.make_problem(**PROBLEM)
    opts = dict(methods=("grid",), grid=2, replicas=2, max_dissipation_aj=1e3, progress=False, held_out=False)
    on = tuning.compare(problem, finalists=3, **opts).results[0]
    off = tuning.compare(problem, finalists=0, **opts).results[0]
    assert "final" not in off and off["evaluations"] == 4
    final = on["final"]
    # the search is the same: its own pick is the plain grid's, and the pick one of its 3 best
    assert final["search_pick"] == pytest.approx(off["gains"]) and len(final["finalists"]) == 3
    assert on["gains"] == final["finalists"][final["picked"]]["gains"] and on["evaluations"] == 4 + 3
    assert final["finalists"][0]["gains"] == pytest.approx(off["gains"])
    # ZN-PI's loop is the last finalist (the grid's 2 best before it): the pick must beat it
    zn = tuning.compare(problem, **(opts | {"methods": ("zn",)})).results[0]["gains"]
    assert final["incumbent"] == 2 and final["finalists"][2]["gains"] == pytest.approx(zn)
    with pytest.raises(aj.ParameterError, match="finalists"):
        tuning.compare(problem, finalists=-1, **opts)


def test_run_scores_average_to_the_objective(runs):
    # each run's share, paired run by run between loops, must add up to the objective itself,
    # with the budget charging (a bound far below what the ramp takes) and on the topography;
    # float32 sums in another order: 1e-5
    from tuning.objective import Budget, combine, combine_runs, run_scores

    _, _, fresh = runs
    values = np.asarray([5.0, 4e4])
    charged = fresh._replace(budget=Budget(dissipation_aj=1e-3))
    for prep in (fresh, charged):
        for robust in ("mean", "worst"):
            scores = np.asarray(run_scores(prep, ("kp", "ki"), values, robust=robust))
            whole = float(tuning.objective(prep, ("kp", "ki"), values, robust=robust))
            assert scores.shape == (2,) and np.mean(scores) == pytest.approx(whole, rel=1e-5)
    plain = float(tuning.objective(fresh, ("kp", "ki"), values))
    assert float(tuning.objective(charged, ("kp", "ki"), values)) > 2 * plain
    metrics = np.asarray(tuning.surface_metrics(fresh, fresh.control, per_replica=True))
    runs_t = np.asarray(combine_runs(metrics, objective="topography"))
    mean_t = float(combine(metrics.mean(axis=1), objective="topography"))
    assert np.mean(runs_t) == pytest.approx(mean_t, rel=1e-5)


def test_a_finalist_replaces_the_incumbent_only_by_a_resolved_margin(monkeypatch, runs):
    from tuning import finalist

    assert finalist.paired_margin([1.0, 2.0, 3.0], [2.0, 3.0, 4.1])["resolved_better"]  # 1 lower every run
    noisy = finalist.paired_margin([1.0, 3.0, 1.5], [2.0, 2.0, 2.0])  # lower on average, not resolved
    assert noisy["mean"] == pytest.approx(-0.5 / 3) and not noisy["resolved_better"]
    assert not finalist.paired_margin([np.nan, 1.0], [2.0, 2.0])["resolved_better"]
    _, _, fresh = runs
    a, b, zn = {"kp": 1.0, "ki": 1e4}, {"kp": 2.0, "ki": 1e4}, {"kp": 3.0, "ki": 1e4}
    table = {
        "unresolved": np.array([[1.0, 3.0], [1.5, 2.0], [2.0, 2.1]]),  # a's mean lowest, its runs split
        "resolved": np.array([[1.0, 1.1], [1.5, 2.0], [2.0, 2.1]]),  # a lower on both runs
    }
    for case, rows in table.items():
        monkeypatch.setattr(finalist, "_scorer", lambda *_, rows=rows: lambda block: rows[: len(block)])
        gains, info = final_pick(fresh, [[(0.0, a), (0.1, b)]], keep=3, incumbent=zn)
        assert [r["fresh"] for r in info["finalists"]] == pytest.approx(rows.mean(axis=1))
        assert info["incumbent"] == 2 and "margin" in info
        if case == "resolved":
            assert gains == a and info["picked"] == 0 and info["margin"]["resolved_better"]
        else:
            assert gains == zn and info["picked"] == 2 and not info["margin"]["resolved_better"]
