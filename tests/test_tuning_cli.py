"""The tuning command line: `afmjax tune` and `afmjax sweep` (JSON contract, resume, bad input)."""

import json
import sys

import numpy as np
import pytest

import afmjax as aj
import tuning
from tuning.cli import main
from tuning.methods import DEFAULT_START

TINY = ["--surfaces", "flat,step", "--periods", "40", "--lines", "1"]


def test_tune_json_contract(capsys, tmp_path):
    args = ["tune", *TINY, "--methods", "simc,grid", "--grid", "2", "--replicas", "2", "--json", "--out", str(tmp_path)]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["problem"]["preset"] == "tapping" and out["problem"]["surfaces"] == ["flat", "step"]
    assert [r["method"] for r in out["results"]] == ["simc", "grid"]
    # a 2 x 2 grid has every point on two of the range's bounds: its pick says so
    assert len(out["results"][1]["on_range_bound"]) == 2 and "on_range_bound" not in out["results"][0]
    for r in out["results"]:
        assert {"method", "gains", "objective", "surfaces", "evaluations", "wall_s"} <= set(r)
        assert set(r["surfaces"]) == {"flat", "step"}
        keys = {"ise_nm2_s", "ise_se_nm2_s", "topography_rmse_nm", "probe_loss_fraction", "peak_force_nN"}
        # what the sample feels: replica mean and 95th percentile of each
        keys |= {k + p for k in tuning.SAMPLE_METRICS for p in ("", "_p95")}
        assert isinstance(r["within_budget"], bool) and isinstance(r["over_budget"], list)
        assert set(r["surfaces"]["step"]) == keys and r["objective_se"] >= 0
    assert (tmp_path / "results.json").exists() and (tmp_path / "responses.png").exists()
    assert (tmp_path / "gains.png").exists()
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["provenance"]["command"] == ["afmjax", *args] and saved["provenance"]["versions"]["jax"]
    assert saved["provenance"]["params"]["k"] == [42.0]
    # the loops as files: each method's, and the best one within the sample budget as loop.toml
    assert {f.name for f in (tmp_path / "loops").iterdir()} == {"simc.toml", "grid.toml"}
    assert saved["loop_file"]["method"] in ("simc", "grid")
    best = next(r for r in saved["results"] if r["method"] == saved["loop_file"]["method"])
    loop = aj.loopfile.read_loop(str(tmp_path / "loop.toml"))
    assert loop.loop["kp"] == pytest.approx(best["gains"]["kp"]) and loop.loop["form"] == "pi"
    assert loop.preset == "tapping" and loop.params == {} and loop.q_effective is None
    capsys.readouterr()
    assert main(["simulate", "--loop", str(tmp_path / "loop.toml"), "--periods", "30", "--json"]) == 0
    sim = json.loads(capsys.readouterr().out)
    assert sim["controller"] == "pi" and sim["amplitude_error_ise_nm2_s"] >= 0
    # the same command again: every method is loaded from OUT/methods, nothing is recomputed
    assert sorted((tmp_path / "methods").iterdir())[0].name == "grid.pkl"
    assert main(args) == 0
    again = json.loads(capsys.readouterr().out)
    assert [r["gains"] for r in again["results"]] == [r["gains"] for r in out["results"]]
    assert [r["wall_s"] for r in again["results"]] == [r["wall_s"] for r in out["results"]]  # the kept entries
    # other settings in the same folder are refused, naming the folder
    assert main([*args[:-5], "--replicas", "3", "--json", "--out", str(tmp_path)]) == 2
    assert "out" in capsys.readouterr().err


def test_tune_over_lines_writes_a_loop_with_feedforward(capsys, tmp_path):
    args = ["tune", "--surfaces", "flat,square", "--periods", "40", "--lines", "2", "--methods", "zn,zn-ff"]
    assert main([*args, "--replicas", "2", "--no-held-out", "--json", "--out", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["problem"]["lines"] == 2
    zn, ff = out["results"]
    # tagged by its feedforward settings among its gains: ZN-PI's feedforward is off, zn-ff's the defaults
    assert ff["gains"]["ff_gain"] == pytest.approx(0.2) and ff["gains"]["ff_bandwidth"] == pytest.approx(2e4)
    assert ff["gains"]["kp"] == zn["gains"]["kp"] and "ff_gain" not in zn["gains"]
    assert zn["topography_ratio_to_zn"] == pytest.approx(1.0) and len(ff["topography_ratio_to_zn_ci95"]) == 2
    loop = aj.loopfile.read_loop(str(tmp_path / "loops" / "zn-ff.toml"))
    assert loop.loop["feedforward"] is True and loop.loop["ff_gain"] == pytest.approx(0.2)
    capsys.readouterr()
    image = ["image", "--loop", str(tmp_path / "loops" / "zn-ff.toml"), "--lines", "2", "--pixels", "4"]
    assert main([*image, "--size-um", "0.05", "--scan-speed-um-s", "100", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["order"] == "sequential"
    assert main([*image, "--order", "independent"]) == 2
    assert "--order" in capsys.readouterr().err


def test_sweep_resumes_from_its_folder(capsys, tmp_path):
    args = ["sweep", *TINY, "--grid", "2", "--chunk", "2", "--out", str(tmp_path / "s"), "--json"]
    assert main(args) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["chunks"] == {"computed": 2, "loaded": 0}
    assert main(args) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["chunks"] == {"computed": 0, "loaded": 2} and again["best"] == first["best"]
    assert again["provenance"]["params"]["Q"][0] == pytest.approx(100.0, rel=1e-3)
    # resumed with another chunk size: refused, naming the chunk the folder holds
    assert main([*args[:-5], "--chunk", "3", "--out", str(tmp_path / "s"), "--json"]) == 2
    assert "invalid chunk=3: 2" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args, name",
    [
        (["tune", "--methods", "magic"], "--methods"),
        (["tune", "--surfaces", "moon"], "surfaces"),
        (["tune", "--kp-range", "3,1"], "--kp-range"),
        (["tune", "--controller", "hybrid"], "--controller"),
        (["tune", "--start", "kd=1e-7"], "--start"),
        (["tune", "--start", "magic=3"], "--start"),
        (["tune", "--start", "ki=-3"], "--start"),
        (["tune", "--periods", "-1"], "--periods"),
        (["sweep", "--out", "x", "--grid", "0"], "--grid"),
        (["tune", "--robust", "median"], "--robust"),
        (["tune", "--steps", "0"], "--steps"),  # refused at once, not blamed on the start gains later
        (["tune", "--lines", "0"], "lines"),
        (["tune", "--lines", "1", "--methods", "grad-ff"], "grad-ff"),
        (["tune", "--line-shift-nm", "-2"], "line_shift"),
        (["tune", "--envelope", "0.5,1"], "--envelope"),
        (["tune", "--envelope", "fast"], "--envelope"),
        (["tune", "--family", "speed=2:1"], "--family"),
        (["tune", "--family", "colour=1:2"], "--family"),
        (["tune", "--sample", "absent.npy", "--family", "height=1:2"], "--family"),
        (["tune", "--seed", "-1"], "--seed"),
        (["tune", "--starts", "0"], "--starts"),
        (["sweep", "--out", "x", "--chunk", "0"], "--chunk"),
        (["sweep", "--out", "x", "--scheduler", "tcp://127.0.0.1:9", "--grid", "2"], "--scheduler"),
    ],
)
def test_bad_tuning_input_exits_2(capsys, args, name):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("afmjax: error:") and name in err and err.count("\n") == 1


def test_other_commands_go_to_the_simulator(capsys):
    assert main(["presets"]) == 0
    assert "tapping" in capsys.readouterr().out


def test_top_level_help_lists_the_tuning_commands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "simulate" in out and "tune" in out and "sweep" in out


@pytest.mark.slow  # ~20-40 s on 2 cores: run with -m slow (CI runs both)
def test_tune_any_loop_setting_from_the_command_line(capsys):
    args = [
        "tune",
        *TINY,
        "--controller",
        "pid",
        "--methods",
        "grad",
        "--start",
        "kp=1,ki=1e4,kd=1e-8",
        "--steps",
        "1",
        "--replicas",
        "1",
        "--truncate-periods",
        "20",
        "--json",
    ]
    assert main(args) == 0
    (result,) = json.loads(capsys.readouterr().out)["results"]
    # Kd is tuned: the one step's points carry the start's, and the pick is the final pick's
    # (those points against ZN-PID's loop, which carries its own Kd)
    assert set(result["gains"]) == {"kp", "ki", "kd"}
    final = result["final"]
    assert any(row["gains"]["kd"] == pytest.approx(1e-8, rel=1e-5) for row in final["finalists"])
    assert result["gains"] == final["finalists"][final["picked"]]["gains"]


def test_tune_and_sweep_dry_runs_estimate_without_running(capsys):
    assert main(["tune", "--dry-run", "--no-calibrate", "--json"]) == 0
    est = json.loads(capsys.readouterr().out)["dry_run"]
    assert "calibration" not in est
    # the default problem: 3 surfaces x 32 replicas judged, a 12 x 12 grid on single runs over the
    # problem and its envelope's corner, each trajectory 4 lines of trace and retrace, every run
    # its own specimen of the default family
    assert est["judged_evaluation"]["trajectories"] == 96 and est["grid"]["trajectories"] == 2 * 432
    assert est["family"] == tuning.family.family_dict(tuning.Family())
    f_drive = float(aj.get_preset("tapping").params.drive_frequency[0])
    assert est["judged_evaluation"]["steps"] == 8 * round(600 / f_drive / 8e-9)
    # the corner: 1.5x the speed over the same line, 1/1.5 of the periods, on 3 x 8 selecting runs
    assert est["envelope"]["factors"] == [1.5, 1.3] and est["envelope"]["trajectories"] == 24
    assert est["envelope"]["steps"] == 8 * round(400 / f_drive / 8e-9)
    assert main(["tune", "--dry-run", "--no-calibrate", "--json", "--family", "off"]) == 0
    assert json.loads(capsys.readouterr().out)["dry_run"]["family"] is None
    assert main(["sweep", "--out", "unused", "--dry-run", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["dry_run"]["trajectories"] == 432


def test_held_out_judging_pairs_every_pick_to_zn_there():
    # the picks judged on conditions no method selected on: twice the speed, a taller and narrower
    # square wave (a problem without one gets one), fresh noise; ZN-PI against itself is exactly 1
    problem = tuning.make_problem(surfaces=("flat", "step"), periods=40.0)
    comp = tuning.compare(problem, methods=("zn", "simc"), replicas=2, progress=False, references=False)
    zn, simc = (e["held_out"] for e in comp.results)
    assert zn["scan_speed_m_s"] == pytest.approx(2 * problem.scan_speed) and zn["seed"] == 1
    pitch = 0.35 * tuning.problem.line_of(problem) / 1e-6  # [um], 0.35 of the (short) line
    assert zn["surfaces"][:2] == ["flat", "step"] and zn["surfaces"][2] == f"square:8,{pitch:.6g}"
    assert zn["ratio_to_zn"] == 1.0 and zn["topography_ratio_to_zn"] == 1.0
    for h in (zn, simc):
        assert len(h["surfaces_topography_rmse_nm"]) == len(h["surfaces_probe_loss_fraction"]) == 3
        assert all(0.0 <= f <= 1.0 for f in h["surfaces_probe_loss_fraction"])
    lo, hi = simc["topography_ratio_to_zn_ci95"]
    assert lo <= simc["topography_ratio_to_zn"] <= hi and simc["ratio_to_zn"] > 0


def test_the_seed_reaches_the_gradient_tuner(monkeypatch):
    # `--seed` / compare(seed=): the raced chains' seed (another search path), 0 by default
    class Stop(Exception):
        pass

    seen = {}

    def fake(smooth, select, start, **kw):
        seen.update(kw)
        raise Stop

    monkeypatch.setattr(sys.modules["tuning.methods"], "raced", fake)
    problem = tuning.make_problem(surfaces=("flat",), periods=20.0, warm_periods=100.0)
    for seed in (0, 7):
        with pytest.raises(Stop):
            tuning.compare(problem, methods=("grad",), replicas=1, seed=seed, max_dissipation_aj=1.0, progress=False)
        assert seen["seed"] == seed


def test_a_calibrated_dry_run_times_the_tuners_iteration(capsys):
    # one iteration of grad (one chain: one program) compiled and run twice on this machine
    args = ["tune", *TINY, "--methods", "zn,grad", "--replicas", "2", "--select-replicas", "2", "--steps", "4"]
    assert main([*args, "--starts", "1", "--dry-run", "--json"]) == 0
    c = json.loads(capsys.readouterr().out)["dry_run"]["calibration"]
    assert c["calibrated_on"] == "grad" and c["iteration_s"] > 0 and c["race_iteration_s"] == c["iteration_s"]
    assert c["gradient_s"] == pytest.approx(4 * c["iteration_s"])  # 4 iterations, one chain
    assert c["total_cold_s"] >= c["total_warm_s"] > c["gradient_s"] and c["ns_per_trajectory_step"] > 0


def test_a_time_budget_cuts_the_gradient_iterations():
    # a budget already spent when the tuner starts: each raced chain makes its first evaluation
    # (the common start) and stops; nothing continues; the pick is the start, judged as usual
    problem = tuning.make_problem(surfaces=("flat",), periods=20.0, warm_periods=100.0)
    spent = dict(replicas=2, select_replicas=2, steps=6, progress=False, references=False, held_out=False)
    comp = tuning.compare(problem, methods=("zn", "grad"), time_budget_s=1e-3, **spent)
    grad = comp.results[1]
    # two chains' first rounds, then the final pick: the start against ZN-PI's loop (its gains,
    # the problem's lock-in bandwidth) on fresh runs, the better of the two the pick
    assert grad["iterations"] == [1, 6] and grad["evaluations"] == 2 * 9 + 2
    final = grad["final"]
    assert final["finalists"][0]["gains"] == pytest.approx(DEFAULT_START, rel=1e-5)
    zn = comp.results[0]["gains"] | {"lockin_bandwidth": problem.lockin_bandwidth}
    assert final["incumbent"] == 1 and final["finalists"][1]["gains"] == pytest.approx(zn, rel=1e-6)
    assert grad["gains"] == final["finalists"][final["picked"]]["gains"]
    # two antithetic pairs per iteration: 5 evaluations a chain's round, not 9
    fewer = tuning.compare(problem, methods=("grad",), time_budget_s=1e-3, directions=2, **spent)
    assert fewer.results[0]["evaluations"] == 2 * 5 + 2
    with pytest.raises(aj.ParameterError, match="time_budget_s"):
        tuning.compare(problem, methods=("zn",), replicas=2, progress=False, time_budget_s=0.0)


def test_a_users_loop_file_is_judged_beside_the_methods(tmp_path):
    # ZN-PI's own gains written as a user's loop file: judged on the same runs, it is ZN-PI exactly
    problem = tuning.make_problem(surfaces=("flat",), periods=20.0, warm_periods=100.0)
    opts = dict(replicas=2, progress=False, references=False, held_out=False)
    zn = tuning.compare(problem, methods=("zn",), **opts).results[0]
    control, spec = aj.make_control("pi", kp=zn["gains"]["kp"], ki=zn["gains"]["ki"])
    aj.write_loop(str(tmp_path / "mine.toml"), control, spec, preset="tapping")
    both = tuning.compare(problem, methods=("zn", f"loop:{tmp_path / 'mine.toml'}"), **opts).results
    mine = both[1]
    assert mine["method"] == "loop-mine" and mine["evaluations"] == 0 and mine["loop_file"].endswith("mine.toml")
    assert mine["ratio_to_zn"] == pytest.approx(1.0, abs=1e-6) and mine["objective"] == pytest.approx(zn["objective"])
    # a loop of another controller is not this problem's: refused, naming --methods
    control, spec = aj.make_control("pid", kp=1.0, ki=1e4, kd=1e-7)
    aj.write_loop(str(tmp_path / "pid.toml"), control, spec)
    with pytest.raises(aj.ParameterError, match="form pi"):
        tuning.compare(problem, methods=("zn", f"loop:{tmp_path / 'pid.toml'}"), **opts)


def test_the_grids_ki_range_follows_the_levers_time_constant():
    from tuning.problem import KI_RANGE, gain_ranges

    assert gain_ranges(tuning.make_problem()) == ((0.1, 30.0), KI_RANGE)  # the tapping lever's own
    soft = aj.replace(
        aj.get_preset("tapping").params,
        k=np.array([2.0]),
        f=np.array([70e3]),
        Q=np.array([200.0]),
        drive_frequency=np.array([70e3]),
    )
    _, (lo, hi) = gain_ranges(tuning.make_problem(params=soft))
    # tau = 2Q/w: 0.91 ms against 112 us, 8.1x slower: the range moves down by that much and
    # holds ZN-PI's Ki on this lever (519 /s, below the tapping lever's floor)
    assert lo == pytest.approx(1e3 * (2 * 100 / (2 * np.pi * 284998.3)) / (2 * 200 / (2 * np.pi * 70e3)), rel=1e-4)
    assert lo < 519 < hi and hi / lo == pytest.approx(1e3)
    # the gradient tuners start at the same place on the lever's scale: Ki scaled alike
    from tuning.methods import DEFAULT_START, default_start

    assert default_start(tuning.make_problem()) == DEFAULT_START
    start = default_start(tuning.make_problem(params=soft))
    assert start["ki"] == pytest.approx(DEFAULT_START["ki"] * lo / KI_RANGE[0]) and start["kp"] == DEFAULT_START["kp"]


def test_an_ise_pick_whose_topography_is_resolvably_worse_is_flagged():
    # a pick that beats ZN-PI's ISE with its topography interval above 1 gets the note; an
    # interval that holds 1, a topography tune, ZN-PI itself and a pick without the ratio do not
    from tuning.cli.tune import topography_note

    worse = {
        "method": "grid",
        "ratio_to_zn": 0.297,
        "topography_ratio_to_zn": 5.08,
        "topography_ratio_to_zn_ci95": [3.37, 6.88],
    }
    note = topography_note(worse, "ise")
    assert note is not None and "5.08 [3.37, 6.88]" in note and "--objective topography" in note
    assert topography_note(worse | {"topography_ratio_to_zn_ci95": [0.84, 1.10]}, "ise") is None
    assert topography_note(worse | {"ratio_to_zn": 1.2}, "ise") is None
    assert topography_note(worse, "topography") is None
    assert topography_note(worse | {"method": "zn"}, "ise") is None
    assert topography_note({"method": "grid", "ratio_to_zn": 0.5}, "ise") is None
