"""End-to-end command line: JSON contract, presets, bad input exits 2 with one line."""

import json
import subprocess
import sys

import pytest

from afmjax.cli import main

KEYS = {
    "preset",
    "mode",
    "dt_s",
    "steps",
    "wall_s",
    "amplitude_nm",
    "tones",
    "modes",
    "mean_deflection_nm",
    "min_distance_nm",
    "peak_force_nN",
    "impacts_per_period",
    "impact_speed_mean_m_s",
    "dissipated_energy_aJ_per_period",
}


def test_simulate_json_contract(capsys, tmp_path):
    plot = tmp_path / "traj.png"
    code = main(
        ["simulate", "--preset", "thesis-single", "--periods", "3", "--window", "2", "--json", "--plot", str(plot)]
    )
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert KEYS <= set(out)
    assert out["preset"] == "thesis-single" and out["mode"] == "exact"
    assert out["steps"] == 30000 and out["dt_s"] == pytest.approx(1e-9)
    assert len(out["tones"]) == 1 and set(out["tones"][0]) == {"frequency_hz", "amplitude_nm", "phase_deg"}
    assert out["impacts_per_period"] > 0
    assert plot.stat().st_size > 10000


def test_bimodal_json_has_two_tones_and_modes(capsys):
    code = main(
        [
            "simulate",
            "--preset",
            "thesis-bimodal",
            "--periods",
            "2",
            "--window",
            "1",
            "--start",
            "free",
            "--json",
            "--base-nm",
            "1000",
        ]
    )
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["tones"]) == 2 and len(out["modes"]) == 2
    assert out["modes"][1]["amplitude_nm"] == pytest.approx(1.0, rel=0.01)


def test_presets_json_lists_every_field(capsys):
    assert main(["presets", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert set(data) == {"thesis-single", "tapping", "thesis-bimodal"}
    fields = data["tapping"]["params"]
    assert fields["Q"] == [pytest.approx(100.0, rel=1e-3)]
    assert fields["k"] == [42.0] and fields["restitution"] == 0.9


@pytest.mark.parametrize(
    "argv, name",
    [
        (["--preset", "nope"], "preset"),
        (["--set", "k=-1"], "k"),
        (["--set", "Q=0"], "Q"),
        (["--set", "f=nan"], "f"),
        (["--set", "restitution=1.5"], "restitution"),
        (["--set", "bogus=1"], "bogus"),
        (["--dt-ns", "500"], "dt"),
        (["--mode", "soft"], "--mode"),
        (["--impact", "bounce"], "--impact"),
        (["--surface", "hills"], "surface"),
        (["--base-nm", "inf"], "--base-nm"),
        (["--periods", "-3"], "--periods"),
        (["--mode", "smooth", "--set", "contact_time=2e-9"], "dt"),
    ],
)
def test_bad_input_exits_2_naming_the_parameter(argv, name, capsys):
    assert main(["simulate", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and name in err and "Traceback" not in err


def test_console_script_exit_status_and_no_traceback():
    proc = subprocess.run(
        [sys.executable, "-m", "afmjax.cli", "simulate", "--set", "Q=-5"], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert "Q" in proc.stderr and "Traceback" not in proc.stderr
    proc = subprocess.run(
        [sys.executable, "-m", "afmjax.cli", "simulate", "--periods", "x"], capture_output=True, text=True
    )
    assert proc.returncode == 2 and "--periods" in proc.stderr


def test_divergence_is_reported_not_returned_as_nan(capsys):
    # an absurdly stiff sample without the impact law: the explicit step goes unstable
    argv = [
        "simulate",
        "--impact",
        "none",
        "--set",
        "E_sample=1e18",
        "--set",
        "E_tip=1e18",
        "--periods",
        "3",
        "--window",
        "1",
        "--start",
        "free",
        "--base-nm",
        "45",
        "--json",
    ]
    assert main(argv) == 3
    captured = capsys.readouterr()
    assert "diverged at step" in captured.err and captured.out == ""


def test_profile_surface_from_csv(tmp_path, capsys):
    csv = tmp_path / "steps.csv"
    csv.write_text("0,6e-9\n5e-7,6e-9\n5.01e-7,12e-9\n1e-6,12e-9\n")
    argv = [
        "simulate",
        "--preset",
        "thesis-single",
        "--periods",
        "3",
        "--window",
        "1",
        "--surface",
        f"profile:{csv}",
        "--scan-speed-um-s",
        "20000",
        "--json",
    ]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["min_distance_nm"] > -1e-3 and out["impacts_per_period"] > 0
    assert main(["simulate", "--surface", f"profile:{tmp_path / 'missing.csv'}"]) == 2
    assert "profile" in capsys.readouterr().err


def test_closed_loop_json_and_plot(capsys, tmp_path):
    plot = tmp_path / "loop.png"
    argv = [
        "simulate",
        "--controller",
        "pi",
        "--ki",
        "2e4",
        "--start",
        "free",
        "--periods",
        "60",
        "--window",
        "20",
        "--json",
        "--plot",
        str(plot),
    ]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    for key in (
        "base_final_nm",
        "amplitude_error_ise_nm2_s",
        "amplitude_error_iae_nm_s",
        "topography_rmse_nm",
        "probe_loss_fraction",
        "peak_force_nN",
    ):
        assert key in out
    assert out["controller"] == "pi" and plot.stat().st_size > 10000


@pytest.mark.parametrize("surface", ["flat", "step"])
def test_closed_loop_under_the_synchronous_demodulator(capsys, surface):
    # the sync estimator from the engaged start (the step surface: its start height is read from
    # a Python float, which once failed)
    argv = [
        "simulate",
        "--surface",
        surface,
        "--controller",
        "pi",
        "--ki",
        "2e4",
        "--estimator",
        "sync",
        "--periods",
        "20",
        "--window",
        "10",
        "--json",
    ]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["estimator"] == "sync"
    if surface == "flat":  # engaged over the flat: the estimate sits at A_r = 45 nm (measured 44.98)
        assert out["amplitude_estimate_final_nm"] == pytest.approx(45.0, abs=0.1)


@pytest.mark.parametrize(
    "argv, name",
    [
        (["--controller", "pi", "--ki", "1e4", "--setpoint", "1.2"], "setpoint"),
        (["--controller", "pi", "--kd", "1e-6"], "kd"),
        (["--controller", "pidd"], "controller"),
        (["--controller", "pi", "--estimator", "psychic"], "estimator"),
        (["--ki", "1e4"], "--ki"),
        (["--periods", "10", "--duration-us", "30"], "--duration-us"),
        (["--controller", "pi", "--ki", "1e4", "--control-every", "0"], "every"),
        (["--controller", "pi", "--ki", "1e4", "--piezo-frequency-hz", "-5"], "piezo_frequency"),
    ],
)
def test_bad_loop_input_exits_2(argv, name, capsys):
    assert main(["simulate", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and name in err


def test_image_json_and_files(capsys, tmp_path):
    plot, arrays = tmp_path / "img.png", tmp_path / "img.npz"
    args = [
        "image",
        "--sample",
        "steps",
        "--size-um",
        "0.05",
        "--lines",
        "2",
        "--pixels",
        "4",
        "--dt-ns",
        "8",
        "--warm-periods",
        "50",
        "--lead-periods",
        "10",
        "--scan-speed-um-s",
        "50",
        "--json",
        "--plot",
        str(plot),
        "--npz",
        str(arrays),
    ]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"topography_rmse_nm", "probe_loss_fraction", "topography_nm", "tone_phase_deg"} <= set(out)
    assert len(out["topography_nm"]) == 2 and len(out["topography_nm"][0]) == 4
    assert plot.stat().st_size > 0 and arrays.stat().st_size > 0


@pytest.mark.parametrize(
    "args, name",
    [
        (["--sample", "moon"], "sample"),
        (["--lines", "0"], "lines"),
        (["--setpoint", "1.5"], "setpoint"),
        (["--controller", "off"], "controller"),
        (["--estimator", "magic"], "estimator"),
        (["--ki", "nan"], "ki"),
    ],
)
def test_image_bad_input_exits_2(capsys, args, name):
    assert main(["image", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("afmjax: error:") and name in err and err.count("\n") == 1


APPROACH_ROW = {
    "base_nm",
    "amplitude_nm",
    "phase_deg",
    "min_distance_nm",
    "peak_force_nN",
    "mean_deflection_nm",
    "dissipated_energy_aJ_per_period",
}


def test_dynamics_approach_json_contract(capsys, tmp_path):
    plot = tmp_path / "approach.png"
    argv = [
        "dynamics",
        "approach",
        "--preset",
        "tapping",
        "--set",
        "drive_amplitude=10e-9",
        "--from-nm",
        "12",
        "--to-nm",
        "9",
        "--step-nm",
        "1",
        "--periods",
        "40",
        "--window",
        "10",
        "--dt-ns",
        "8",
        "--json",
        "--plot",
        str(plot),
    ]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert [r["base_nm"] for r in out["approach"]] == [12, 11, 10, 9]
    assert [r["base_nm"] for r in out["retract"]] == [9, 10, 11, 12]
    for row in out["approach"] + out["retract"]:
        assert APPROACH_ROW <= set(row)
    far = out["approach"][0]  # 2 nm above the free swing: free, -90 deg at resonance
    assert far["amplitude_nm"] == pytest.approx(10.0, rel=2e-3) and far["phase_deg"] == pytest.approx(-90, abs=1)
    assert out["approach"][-1]["amplitude_nm"] < 9.5  # the sample cuts the swing
    assert plot.stat().st_size > 0


def test_dynamics_bifurcation_json(capsys):
    argv = [
        "dynamics",
        "bifurcation",
        "--preset",
        "thesis-single",
        "--set",
        "restitution=0.5",
        "--parameter",
        "base",
        "--values",
        "40e-9,45e-9",
        "--periods",
        "120",
        "--window",
        "8",
        "--dt-ns",
        "4",
        "--json",
    ]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["parameter"] == "base" and len(out["strobe_nm"]) == 2
    assert out["regimes"][0] == "period-1" and out["periods"][1] == 2


@pytest.mark.parametrize(
    "argv, name",
    [
        (["dynamics", "approach", "--from-nm", "5", "--to-nm", "4", "--step-nm", "-1"], "step_nm"),
        (["dynamics", "approach", "--from-nm", "5", "--to-nm", "4", "--step-nm", "1", "--mode", "x"], "--mode"),
        (["dynamics", "bifurcation", "--values", "1:2"], "--values"),
        (["dynamics", "bifurcation", "--parameter", "nope", "--values", "1,2"], "parameter"),
        (["dynamics", "bifurcation", "--parameter", "ki", "--values", "1,2"], "parameter"),
        (["dynamics", "regimes", "--x-values", "a:b:3", "--y-values", "1,2"], "--x-values"),
        (["dynamics", "approach", "--from-nm", "5", "--to-nm", "4", "--step-nm", "1", "--window", "0"], "--window"),
    ],
)
def test_dynamics_bad_input_exits_2(argv, name, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert name in err and "Traceback" not in err


def test_reproduce_bad_figure_name_exits_2(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path / "x"), "--figures", "fig9_9"]) == 2
    assert "--figures" in capsys.readouterr().err
