"""The screen of the search box (tuning.screen) and chains started from its points."""

import numpy as np
import pytest

import afmjax as aj
import tuning
from tuning.objective import BOUNDS
from tuning.screen import latin_hypercube, screen, screen_points


def test_latin_hypercube_puts_one_point_in_every_stratum_of_every_axis():
    x = latin_hypercube(50, 4, seed=3)
    assert x.shape == (50, 4) and np.all((x > 0) & (x < 1))
    for axis in x.T:
        assert sorted(np.floor(axis * 50).astype(int)) == list(range(50))
    assert np.array_equal(x, latin_hypercube(50, 4, seed=3))  # a seed fixes the design
    assert not np.allclose(x, latin_hypercube(50, 4, seed=4))
    with pytest.raises(aj.ParameterError, match="n"):
        latin_hypercube(0, 4, seed=0)


def test_screen_points_fill_the_box_about_the_start_within_the_bounds():
    start = {"kp": 10.0, "ki": 1e5, "ff_gain": 1.0}
    names, values = screen_points(start, n=64, span=8.0, seed=0)
    assert names == ("kp", "ki", "ff_gain") and values.shape == (64, 3)
    assert values[0].tolist() == pytest.approx([10.0, 1e5, 1.0])  # the start is screened too
    lo = np.array([10.0 / 8, 1e5 / 8, 1.0 / 8])
    hi = np.array([80.0, 8e5, BOUNDS["ff_gain"][1]])  # x 8 would pass the learning's bound of 2
    assert np.all(values >= lo * (1 - 1e-9)) and np.all(values <= hi * (1 + 1e-9))
    # log-uniform: each axis's strata equal in log units
    u = (np.log(values[1:]) - np.log(lo)) / (np.log(hi) - np.log(lo))
    for axis in u.T:
        assert sorted(np.floor(axis * 63).astype(int)) == list(range(63))
    with pytest.raises(aj.ParameterError, match="span"):
        screen_points(start, span=1.0)


@pytest.fixture(scope="module")
def small():
    problem = tuning.make_problem(surfaces=("flat", "ramp"), periods=20.0, warm_periods=100.0)
    prep = tuning.prepare(problem)
    return tuning.replicate(prep, 1, offset=2), tuning.replicate(prep, 2, offset=2)


def test_screen_rescores_its_best_on_the_selecting_runs(small):
    cheap, select = small
    start = {"kp": 1.0, "ki": 1e4}
    found = screen(cheap, select, start, n=16, keep=3, seed=1, progress=False)
    assert found["evaluations"] == 19 and found["objective"].shape == (16,)
    # the kept points are the cheap runs' best three, best first by the selecting runs' objective
    best3 = np.argsort(found["objective"])[:3]
    kept = [tuple(g[k] for k in start) for _, g in found["kept"]]
    assert sorted(kept) == sorted(tuple(found["values"][i]) for i in best3)
    scores = [v for v, _ in found["kept"]]
    assert scores == sorted(scores)
    for value, gains in found["kept"]:  # the same objective as the tuners', two compilations' rounding
        direct = float(tuning.objective(select, tuple(start), [gains["kp"], gains["ki"]]))
        assert value == pytest.approx(direct, rel=2e-3)
    with pytest.raises(aj.ParameterError, match="keep"):
        screen(cheap, select, start, n=16, keep=0, progress=False)


def test_raced_chains_start_from_their_origins(small):
    _, select = small
    start = {"kp": 1.0, "ki": 1e4}
    origins = [{"kp": 2.0, "ki": 5e3}, {"ki": 2e4, "kp": 0.5}]  # either order of names
    raced = tuning.raced(
        None,
        select,
        start,
        starts=2,
        steps=2,
        race_fraction=1.0,
        origins=origins,
        gradient="smoothing",
        directions=2,
        progress=False,
    )
    firsts = [points[0][1] for points in raced.points]
    assert firsts[0] == pytest.approx({"kp": 2.0, "ki": 5e3}) and firsts[1] == pytest.approx({"kp": 0.5, "ki": 2e4})
    with pytest.raises(aj.ParameterError, match="origins"):
        tuning.raced(None, select, start, starts=2, steps=2, origins=origins[:1], gradient="smoothing", progress=False)


def test_the_search_screens_over_lines_and_not_on_one_line(capsys):
    from tuning.cli import main
    from tuning.methods import DIRECTIONS, STALL, search_defaults

    over_lines = {"steps": 12, "learning_rate": 0.3, "screen": 128, "stall": STALL, "directions": DIRECTIONS}
    one_line = {"steps": 24, "learning_rate": 1.0, "screen": 0, "stall": 0, "directions": 4}
    assert search_defaults(tuning.make_problem(lines=4)) == over_lines
    assert search_defaults(tuning.make_problem()) == one_line
    assert main(["tune", "--dry-run", "--no-calibrate"]) == 0
    out = capsys.readouterr().out
    assert "grad-ff's screen: 128 points" in out and "2 chains of 12," in out
    assert main(["tune", "--dry-run", "--no-calibrate", "--screen", "0", "--steps", "20"]) == 0
    out = capsys.readouterr().out
    assert "screen" not in out and "2 chains of 20," in out
    assert main(["tune", "--dry-run", "--no-calibrate", "--screen", "8"]) == 2  # too few to screen
    assert main(["tune", "--dry-run", "--no-calibrate", "--stall", "-1"]) == 2
    assert "--stall" in capsys.readouterr().err
    assert main(["tune", "--dry-run", "--no-calibrate", "--directions", "2", "--stall", "3"]) == 0
    assert "each 5 exact evaluations" in (out := capsys.readouterr().out) and "ends after 3 without" in out
    assert main(["tune", "--dry-run", "--no-calibrate", "--directions", "0"]) == 2
    assert "--directions" in capsys.readouterr().err
