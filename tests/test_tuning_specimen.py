"""A tuning problem made from a measured image: its lines in blocks, every other block held out."""

import json

import jax
import numpy as np
import pytest

import afmjax as aj
import tuning
from tuning.cli import main
from tuning.objective import surface_metrics
from tuning.problem import held_out_problem, prepare, surface_labels
from tuning.specimen import row_blocks, sample_problem, split_blocks

NM = 1e-9
PIXEL_NM = 2.0


def _rows_image(rows=32, cols=32):
    """Heights [nm] that grow by 0.1 nm a row and are constant along a row: linear in y, so a
    line between pixel centres has the bilinear height exactly, (v - 1/2) x 0.1 nm."""
    return np.repeat((0.1 * np.arange(rows))[:, None], cols, axis=1)


def test_the_blocks_are_the_lines_a_microscope_scans_in_order():
    smp = aj.specimen.image_sample(_rows_image(), PIXEL_NM, name="rows")
    blocks = row_blocks(smp, scan_lines=8, lines=2, scan_speed=1e-4, points=64)
    assert [label for label, _ in blocks] == [f"rows lines {2 * b}-{2 * b + 1}" for b in range(4)]
    size = 32 * PIXEL_NM * NM
    for b, (_, block) in enumerate(blocks):
        assert np.shape(block.table_h) == (2, 64) and np.shape(block.p) == (2, 5)
        for j in range(2):
            y = (2 * b + j + 0.5) * size / 8  # line k at (k + 1/2) L / N
            expected = (y / (PIXEL_NM * NM) - 0.5) * 0.1 * NM
            np.testing.assert_allclose(block.table_h[j], expected, rtol=1e-12, atol=1e-20)
        np.testing.assert_allclose(block.scan_speed, 1e-4)
    assert split_blocks(4) == ((0, 2), (1, 3)) and split_blocks(5) == ((0, 2, 4), (1, 3))
    with pytest.raises(aj.ParameterError, match="blocks"):
        split_blocks(1)
    with pytest.raises(aj.ParameterError, match="scan_lines"):
        row_blocks(smp, scan_lines=6, lines=4, scan_speed=1e-4)


def test_the_problem_selects_on_even_blocks_and_holds_out_the_odd_ones():
    smp = aj.specimen.image_sample(_rows_image(), PIXEL_NM, name="rows")
    problem = sample_problem([smp], scan_lines=8, lines=2, scan_speed=1e-4, points=64)
    assert surface_labels(problem) == ("lines 0-1", "lines 4-5")
    held = held_out_problem(problem)
    assert surface_labels(held) == ("lines 2-3", "lines 6-7") and held.envelope is None
    assert held.scan_speed == problem.scan_speed and held.periods == problem.periods  # the same scan
    second = row_blocks(smp, scan_lines=8, lines=2, scan_speed=1e-4, points=64)[1][1]
    np.testing.assert_allclose(held.surfaces[0].table_h, second.table_h)
    # the run is one line across the image at the scan speed
    f = float(aj.get_preset("tapping").params.drive_frequency[0])
    assert problem.periods == pytest.approx(64e-9 / 1e-4 * f) and problem.line_length == pytest.approx(64e-9)
    record = tuning.problem_dict(problem)["specimen"]
    assert record["held_out"] == ["lines 2-3", "lines 6-7"] and record["scan_lines"] == 8
    # two files share one table, each block named by its file; they must share a scan size
    other = aj.specimen.image_sample(_rows_image(), PIXEL_NM, name="other")
    both = sample_problem([smp, other], scan_lines=8, lines=2, scan_speed=1e-4, points=64)
    assert surface_labels(both)[2] == "other lines 0-1" and len(held_out_problem(both).surfaces) == 4
    wide = aj.specimen.image_sample(_rows_image(), 2 * PIXEL_NM, name="wide")
    with pytest.raises(aj.ParameterError, match="one scan size"):
        sample_problem([smp, wide], scan_lines=8, lines=2, scan_speed=1e-4)
    with pytest.raises(aj.ParameterError, match="periods"):
        sample_problem([smp], scan_lines=8, lines=2, periods=100.0)


def test_a_block_of_one_line_repeated_is_that_line_scanned_again():
    # a sample that does not change along y: every line of a block is the same profile, so the
    # block's raster must be the raster of that profile over lines that do not shift
    x_heights = np.tile(3.0 * (np.arange(24) % 8 >= 4), (24, 1))  # 3 nm bars along x
    smp = aj.specimen.image_sample(x_heights, PIXEL_NM, name="bars")
    problem = sample_problem([smp], scan_lines=4, lines=2, scan_speed=4e-4, points=64, warm_periods=200.0)
    line = jax.tree.map(lambda a: np.asarray(a)[0], problem.surfaces[0])
    flat = tuning.make_problem(
        surfaces=(line,),
        lines=2,
        line_shift=0.0,
        line_length=problem.line_length,
        periods=problem.periods,
        scan_speed=problem.scan_speed,
        warm_periods=200.0,
    )
    control, _ = aj.make_control("pi", kp=3.0, ki=3e4)
    a = np.asarray(surface_metrics(prepare(problem), control))[0]
    b = np.asarray(surface_metrics(prepare(flat), control))[0]
    np.testing.assert_allclose(a, b, rtol=1e-6)
    assert a[1] > 0.1  # the bars are tracked with an error: a topography RMSE of the loop


def test_a_tiny_tune_on_a_measured_grid(tmp_path, capsys):
    z = np.zeros((16, 16))
    z[4:12, 5:9] = 3.0  # a 3 nm particle, 8 x 4 pixels
    path = tmp_path / "particle.npy"
    np.save(path, z)
    args = ["tune", "--sample", str(path), "--pixel-nm", "1", "--scan-speed-um-s", "100", "--lines", "2"]
    args += ["--scan-lines", "4", "--methods", "zn,zn-ff", "--replicas", "2", "--envelope", "off", "--json"]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["problem"]["objective"] == "topography"  # on a specimen, what the image shows
    specimen = out["problem"]["specimen"]
    assert specimen["selected"] == ["lines 0-1"] and specimen["held_out"] == ["lines 2-3"]
    zn, ff = out["results"]
    assert set(zn["surfaces"]) == {"lines 0-1"} and zn["held_out"]["surfaces"] == ["lines 2-3"]
    assert zn["held_out"]["topography_ratio_to_zn"] == pytest.approx(1.0)
    assert len(ff["held_out"]["topography_ratio_to_zn_ci95"]) == 2


@pytest.mark.parametrize(
    "extra, flag",
    [
        (["--surfaces", "flat"], "--surfaces"),
        (["--periods", "100"], "--periods"),
        (["--scan-lines", "5"], "--scan-lines"),
        (["--lines", "1"], "--lines"),
        (["--level", "tilt"], "--level"),
    ],
)
def test_bad_sample_tunes_exit_2(tmp_path, capsys, extra, flag):
    path = tmp_path / "z.npy"
    np.save(path, np.zeros((8, 8)))
    assert main(["tune", "--sample", str(path), "--pixel-nm", "1", "--lines", "2", *extra, "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert flag in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_a_missing_sample_and_lines_without_one_exit_2(tmp_path, capsys):
    assert main(["tune", "--sample", str(tmp_path / "none.npy"), "--pixel-nm", "1", "--dry-run"]) == 2
    assert "--sample" in capsys.readouterr().err
    assert main(["tune", "--scan-lines", "8", "--dry-run"]) == 2
    assert "--scan-lines" in capsys.readouterr().err


def test_the_topography_objective_is_the_squared_rmse():
    from tuning.objective import METRICS, combine

    metrics = np.zeros((2, len(METRICS)))
    metrics[:, 0] = [1.0, 3.0]  # ISE
    metrics[:, 1] = [2.0, 4.0]  # topography RMSE [nm]
    assert float(combine(metrics)) == pytest.approx(2.0)
    assert float(combine(metrics, objective="topography")) == pytest.approx(10.0)
    assert float(combine(metrics, objective="topography", robust="worst")) == pytest.approx(16.0)
    with pytest.raises(aj.ParameterError, match="objective"):
        tuning.make_problem(objective="image")


def test_the_probe_loss_bound_penalises_time_off_the_sample():
    from tuning.objective import BUDGET_PENALTY, METRICS, Budget, combine, over_budget

    metrics = np.zeros((2, len(METRICS)))
    metrics[:, 1] = [2.0, 4.0]
    metrics[:, METRICS.index("probe_loss_fraction")] = [0.0, 0.02]
    # a bound of 0: the excess is relative to 1 % of the run (2x over), the second surface only
    budget = Budget(probe_loss=0.0)
    expected = (4.0 + 16.0 * (1 + BUDGET_PENALTY * 2.0)) / 2
    assert float(combine(metrics, objective="topography", budget=budget)) == pytest.approx(expected)
    assert over_budget(metrics, budget).tolist() == [False, True]
    assert over_budget(metrics, Budget(probe_loss=0.05)).tolist() == [False, False]


@pytest.mark.parametrize("objective", ["ise", "topography"])
def test_grad_ff_starts_from_the_grids_pick_on_a_topography_tune(monkeypatch, objective):
    # ZN-PI's own time off the sample bounds a topography tune: its point sits on the bound's
    # edge, so grad-ff starts from the grid's pick there (where the grid ran), from ZN-PI's else
    import types

    from tuning import methods
    from tuning.zn import Ultimate, zn_rules

    problem = tuning.make_problem(lines=2, objective=objective)
    stub = types.SimpleNamespace(params=aj.get_preset("tapping").params, problem=problem)
    grid = {"names": ["kp", "ki"], "values": np.array([[1.0, 1e4], [2.5, 3e3], [9.0, 1e5]]), "objective": [3, 1, 2]}
    ultimate = Ultimate(20.0, 1e-4, 0)
    shared = {"ultimate": ultimate, "grid": grid}
    ctx = methods.Context(problem, stub, stub, {}, 2, "mean", {"start": dict(methods.DEFAULT_START)}, False, shared)
    seen = {}

    def gradient(ctx, start, history):  # what the tuner would return, its start recorded
        seen["start"] = start
        return methods.MethodResult(dict(start), 0, 0, {}, {})

    monkeypatch.setattr(methods, "_gradient", gradient)
    result = methods.REGISTRY["grad-ff"](ctx)
    assert result.parts["grad_ff_pick"] == seen["start"]  # for grad-adapt's start
    zn_pi = zn_rules(ultimate.ku, ultimate.tu)["pi"]
    expected = {"kp": 2.5, "ki": 3e3} if objective == "topography" else {"kp": zn_pi["kp"], "ki": zn_pi["ki"]}
    assert {k: seen["start"][k] for k in ("kp", "ki")} == pytest.approx(expected)
    assert seen["start"]["ff_gain"] == methods.FF_START["ff_gain"]
