"""The family of calibration specimens (tuning.family): its draws, their streams and the runs they make."""

import dataclasses

import numpy as np
import pytest

import afmjax as aj
import tuning
from tuning.family import FAMILY_AXES, Family, draw_factors, draw_surfaces, parse_family
from tuning.problem import held_out_problem, line_of

NM = 1e-9


def test_draws_lie_in_the_stated_ranges_and_fill_them():
    family = Family(
        height=(0.5, 2.0),
        pitch=(0.8, 1.25),
        edge=(0.01, 0.02),
        drift=(0.002, 0.004),
        speed=(0.7, 1.4),
        jitter=(0.1, 0.3),
        surge=(1.5, 3.0),
        scatter=(0.2, 0.6),
    )
    draws = [draw_factors(family, 0, s, k) for s in range(3) for k in range(400)]
    for axis in FAMILY_AXES:
        values = np.abs([d[axis] for d in draws])  # drift: either way, its size in the range
        lo, hi = getattr(family, axis)
        assert values.min() >= lo and values.max() <= hi
        assert values.min() < lo + 0.02 * (hi - lo) and values.max() > hi - 0.02 * (hi - lo)
    # the factors log-uniform: as many draws below the range's geometric middle as above (1200
    # draws: a binomial's 3 sigma is 4.3 %)
    heights = np.asarray([d["height"] for d in draws])
    assert abs(np.mean(heights < 1.0) - 0.5) < 0.045
    signs = np.sign([d["drift"] for d in draws])
    assert abs(np.mean(signs > 0) - 0.5) < 0.045


def test_jitter_scales_each_line_within_its_bounds_and_leaves_the_other_draws():
    # each line's heights times its own factor in 1 +- j; without jitter the draws are those of
    # a family without the axis (the jitter is drawn after the rest)
    problem = tuning.make_problem(lines=4, family=Family(jitter=(0.4, 0.4)), periods=40.0)
    line = line_of(problem)
    blocks = draw_surfaces(problem, line, problem.scan_speed, seed=0, streams=np.arange(3))
    plain = draw_surfaces(
        tuning.make_problem(lines=4, family=Family(), periods=40.0),
        line,
        problem.scan_speed,
        seed=0,
        streams=np.arange(3),
    )
    for s in (1, 2):  # the ramp and the square
        for k in range(3):
            h, h0 = np.asarray(blocks[s][k].table_h), np.asarray(plain[s][k].table_h)
            top = h.max(axis=1) / h0.max(axis=1)
            assert np.all((top >= 0.6 - 1e-9) & (top <= 1.4 + 1e-9)) and np.ptp(top) > 0.05
            np.testing.assert_allclose(h, h0 * top[:, None], rtol=1e-6, atol=1e-15)
            np.testing.assert_array_equal(np.asarray(blocks[s][k].x_start), np.asarray(plain[s][k].x_start))
    assert draw_factors(Family(), 0, 1, 5)["jitter"] == 0.0


def test_a_surge_scales_the_later_lines_of_a_run_and_leaves_the_other_draws():
    # the later half of a run's lines (from line lines // 2) times the run's one drawn factor; the
    # draws before it (jitter's included) are those of a family without the axis
    problem = tuning.make_problem(lines=4, family=Family(jitter=(0.2, 0.2), surge=(2.0, 4.0)), periods=40.0)
    line = line_of(problem)
    blocks = draw_surfaces(problem, line, problem.scan_speed, seed=0, streams=np.arange(3))
    jittered = tuning.make_problem(lines=4, family=Family(jitter=(0.2, 0.2)), periods=40.0)
    plain = draw_surfaces(jittered, line, problem.scan_speed, seed=0, streams=np.arange(3))
    for k in range(3):
        a, b = draw_factors(problem.family, 0, 2, k), draw_factors(jittered.family, 0, 2, k)
        assert 2.0 <= a["surge"] <= 4.0 and b["surge"] == 1.0
        assert {x: v for x, v in a.items() if x != "surge"} == {x: v for x, v in b.items() if x != "surge"}
        h, h0 = np.asarray(blocks[2][k].table_h), np.asarray(plain[2][k].table_h)  # the square
        factor = h.max(axis=1) / h0.max(axis=1)
        np.testing.assert_allclose(factor[:2], 1.0, rtol=1e-6)
        np.testing.assert_allclose(factor[2:], draw_factors(problem.family, 0, 2, k)["surge"], rtol=1e-6)
    assert draw_factors(Family(), 0, 1, 5)["surge"] == 1.0
    with pytest.raises(aj.ParameterError, match="surge"):
        parse_family("surge=0.01:2", 4)


def test_a_scatter_makes_the_later_lines_unlike_and_leaves_the_earlier_lines_and_other_draws():
    # from line lines // 2 on every line's heights times its own factor in 1 +- s (s drawn per
    # run), on top of the surge; the lines before and every other draw are the family's without it
    surged = Family(jitter=(0.2, 0.2), surge=(2.0, 4.0))
    problem = tuning.make_problem(lines=6, family=dataclasses.replace(surged, scatter=(0.5, 0.8)), periods=40.0)
    plain_problem = tuning.make_problem(lines=6, family=surged, periods=40.0)
    line = line_of(problem)
    blocks = draw_surfaces(problem, line, problem.scan_speed, seed=0, streams=np.arange(3))
    plain = draw_surfaces(plain_problem, line, problem.scan_speed, seed=0, streams=np.arange(3))
    for k in range(3):
        a, b = draw_factors(problem.family, 0, 2, k), draw_factors(surged, 0, 2, k)
        assert 0.5 <= a["scatter"] <= 0.8 and b["scatter"] == 0.0
        assert {x: v for x, v in a.items() if x != "scatter"} == {x: v for x, v in b.items() if x != "scatter"}
        h, h0 = np.asarray(blocks[2][k].table_h), np.asarray(plain[2][k].table_h)  # the square
        factor = h.max(axis=1) / h0.max(axis=1)
        np.testing.assert_allclose(factor[:3], 1.0, rtol=1e-6)
        late = factor[3:]
        assert np.all((late >= 1 - a["scatter"] - 1e-6) & (late <= 1 + a["scatter"] + 1e-6))
        assert np.ptp(late) > 0.05  # the later lines differ from one another
        np.testing.assert_allclose(h, h0 * factor[:, None], rtol=1e-6, atol=1e-15)
    assert draw_factors(Family(), 0, 1, 5)["scatter"] == 0.0
    with pytest.raises(aj.ParameterError, match="scatter"):
        parse_family("scatter=0:1.5", 4)


def test_a_runs_draw_is_its_streams_whatever_the_batch():
    # common random numbers: run k is the same specimen in any batch holding it, under any gains
    family = Family()
    assert draw_factors(family, 0, 1, 33) == draw_factors(family, 0, 1, 33)
    assert draw_factors(family, 0, 1, 33) != draw_factors(family, 0, 1, 34)
    assert draw_factors(family, 0, 1, 33) != draw_factors(family, 0, 2, 33)
    assert draw_factors(family, 0, 1, 33) != draw_factors(family, 1, 1, 33)
    problem = tuning.make_problem(lines=3, family=family, periods=40.0)
    line = line_of(problem)
    wide = draw_surfaces(problem, line, problem.scan_speed, seed=0, streams=np.arange(30, 38))
    narrow = draw_surfaces(problem, line, problem.scan_speed, seed=0, streams=np.arange(33, 35))
    for s in range(3):
        for k in range(2):
            for a, b in zip(
                dataclasses.astuple(wide[s][3 + k])[:7], dataclasses.astuple(narrow[s][k])[:7], strict=True
            ):
                assert np.array_equal(a, b)


def test_a_drawn_block_moves_its_features_by_the_drawn_drift_at_the_drawn_speed():
    problem = tuning.make_problem(surfaces=("square:4,0.15",), lines=4, family=Family(), periods=300.0)
    line = line_of(problem)
    (row,) = draw_surfaces(problem, line, problem.scan_speed, seed=0, streams=[5])
    (block,) = row
    f = draw_factors(problem.family, 0, 0, 5)
    assert block.p.shape == (4, 5)  # a block of four lines
    assert block.x_start == pytest.approx(-f["drift"] * line * np.arange(4), abs=1e-18)
    assert np.all(block.scan_speed == pytest.approx(problem.scan_speed * f["speed"]))
    h = np.asarray(block.table_h[0])
    assert h.max() == pytest.approx(4 * NM * f["height"])  # the spec's height, drawn
    x = np.asarray(block.table_x[0])
    rises = x[1:][(np.diff(h) > 0)]  # the start of each rise
    assert np.diff(rises) == pytest.approx(0.15e-6 * f["pitch"])
    edge = x[np.argmax(np.diff(h) > 0) + 1] - x[np.argmax(np.diff(h) > 0)]
    assert edge == pytest.approx(f["edge"] * 0.15e-6 * f["pitch"])


def test_replicated_runs_meet_the_draws_of_their_own_streams():
    problem = tuning.make_problem(surfaces=("flat", "square"), lines=2, family=Family(), periods=40.0)
    prep = tuning.prepare(problem)
    judge = tuning.replicate(prep, 3, noise="instrument")
    select = tuning.replicate(prep, 2, offset=3, noise="instrument")
    # (surfaces x replicas) runs, each its own block; judging and selecting draws disjoint
    assert judge.surfaces.p.shape[:2] == (6, 2) and select.surfaces.p.shape[:2] == (4, 2)
    speeds = np.asarray(judge.surfaces.scan_speed)[:, 0]
    assert len(set(speeds.round(12))) == 6
    assert not set(speeds.round(12)) & set(np.asarray(select.surfaces.scan_speed)[:, 0].round(12))
    line = line_of(problem)
    expect = draw_surfaces(problem, line, problem.scan_speed, seed=0, streams=[3, 4])
    assert np.array_equal(select.surfaces.table_h[3], expect[1][1].table_h)
    # and a replicate of the selecting runs (the final pick's fresh ones) draws from the problem again
    fresh = tuning.replicate(select, 2, offset=5)
    assert np.array_equal(
        fresh.surfaces.table_h[0], draw_surfaces(problem, line, problem.scan_speed, seed=0, streams=[5])[0][0].table_h
    )


def test_the_held_out_conditions_lie_outside_the_default_family():
    problem = tuning.make_problem(lines=4, family=Family())
    held = held_out_problem(problem)
    family = Family()
    assert held.family is None and held.envelope is None
    assert held.scan_speed / problem.scan_speed > family.speed[1]
    (square,) = [s for s in held.surfaces if s.startswith("square")]
    h, p = (float(v) for v in square.split(":")[1].split(","))
    assert h / 5.0 > family.height[1]
    assert p / (line_of(problem) / 2 / 1e-6) < family.pitch[0]


def test_a_bad_family_is_named():
    assert parse_family("auto", 4) == Family() and parse_family("auto", 1) is None and parse_family("off", 4) is None
    assert parse_family("speed=1:2,height=0.9", 4) == Family(speed=(1.0, 2.0), height=(0.9, 0.9))
    for text, axis in (
        ("speed=2:1", "speed"),
        ("edge=0.5:0.6", "edge"),
        ("colour=1:2", "colour"),
        ("drift=a", "drift"),
    ):
        with pytest.raises(aj.ParameterError, match=axis) as err:
            parse_family(text, 4)
        assert err.value.name == "--family"
    with pytest.raises(aj.ParameterError, match="family"):
        tuning.make_problem(lines=4, family=Family(height=(2.0, 1.0)))


def test_the_runs_of_a_family_are_each_scanned_over_its_own_draw():
    # the grid's and the screen's batched sweep reads one surface for all of a surface's runs
    # (`by_surface`); a family's runs differ, and every path gives each run its own
    problem = tuning.make_problem(surfaces=("square",), lines=2, family=Family(), periods=30.0, warm_periods=100.0)
    runs = tuning.replicate(tuning.prepare(problem), 2, noise="offset")
    control = dataclasses.replace(runs.control, kp=2.0, ki=2e4)
    batched = np.asarray(tuning.surface_metrics(runs, control, per_replica=True))
    by_surface = np.asarray(tuning.surface_metrics(runs, control, per_replica=True, by_surface=True))
    np.testing.assert_array_equal(batched, by_surface)
    # each run as a problem of its own (one replica on that stream): the same numbers
    alone = tuning.replicate(tuning.prepare(problem), 1, offset=1, noise="offset")
    own = np.asarray(tuning.surface_metrics(alone, control, per_replica=True))
    ise = tuning.METRICS.index("ise_nm2_s")
    assert own[0, 0, ise] == pytest.approx(batched[0, 1, ise], rel=1e-4)
    assert batched[0, 0, ise] != pytest.approx(batched[0, 1, ise], rel=1e-2)  # two specimens, two errors
