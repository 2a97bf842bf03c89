"""What a new user meets: one meaning of base height, engaged closed loops, --dry-run and the
memory refusal, provenance, --version, presets in readable units, profile CSVs."""

import json

import numpy as np
import pytest

import afmjax as aj
from tuning.cli import main

SHORT = ["--periods", "4", "--window", "2", "--quiet", "--json"]


def _run(capsys, argv):
    code = main(argv)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_version(capsys):
    code, out, _ = _run(capsys, ["--version"])
    assert code == 0 and out.strip() == f"afmjax {aj.__version__}"


@pytest.mark.parametrize(
    "preset, surface, sigma0", [("tapping", "flat", 6.0), ("tapping", "ramp", 1.0), ("thesis-single", "flat", 6.0)]
)
def test_base_height_is_above_the_surface_under_the_tip(capsys, preset, surface, sigma0):
    code, out, err = _run(capsys, ["simulate", "--preset", preset, "--surface", surface, *SHORT])
    assert code == 0, err
    o = json.loads(out)
    height = aj.get_preset(preset).base_height * 1e9
    assert o["base_height_nm"] == pytest.approx(height) and o["base_nm"] == pytest.approx(height + sigma0)
    code, out, _ = _run(capsys, ["simulate", "--preset", preset, "--surface", surface, "--base-nm", "30", *SHORT])
    assert json.loads(out)["base_nm"] == pytest.approx(30.0 + sigma0)


def test_thesis_single_keeps_the_dissertations_absolute_base():
    pre = aj.get_preset("thesis-single")  # 39 nm above its 6 nm flat: b = 45 nm, as run in section 4.1
    assert pre.base_height + 6e-9 == pytest.approx(pre.params.base)


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["--base-nm", "-2"], "--base-nm"),
        (["--set", "base=1e-8"], "--set"),
        (["--start", "engaged"], "--start"),
        (["--periods", "1e12"], "periods"),
    ],
)
def test_bad_base_and_start_exit_2(capsys, argv, flag):
    code, _, err = _run(capsys, ["simulate", *argv, "--quiet"])
    assert code == 2 and err.startswith(f"afmjax: error: invalid {flag}") and len(err.strip().splitlines()) == 1


def test_base_inside_the_sample_runs_when_asked(capsys):
    code, out, err = _run(capsys, ["simulate", "--base-nm", "-1", "--allow-base-inside", *SHORT])
    assert code == 0, err
    assert json.loads(out)["base_height_nm"] == pytest.approx(-1.0)


def test_closed_loop_starts_engaged(capsys):
    argv = ["simulate", "--controller", "pi", "--ki", "2e4", "--periods", "20", "--window", "10", "--quiet", "--json"]
    code, out, err = _run(capsys, argv)
    assert code == 0, err
    o = json.loads(out)
    assert o["start"] == "engaged"
    # engaged over the 6 nm flat: the estimate holds A_r = 45 nm and the base stays within a
    # fraction of a nm of where engaging left it (from rest it would climb by ~700 nm first)
    assert o["amplitude_estimate_final_nm"] == pytest.approx(45.0, abs=0.2)
    assert abs(o["base_final_nm"] - o["base_nm"]) < 2.0 and o["probe_loss_fraction"] == 0.0


def test_json_and_plot_record_provenance(capsys, tmp_path):
    from PIL import Image

    argv = ["simulate", "--set", "Q=250", "--plot", str(tmp_path / "t.png"), *SHORT]
    code, out, _ = _run(capsys, argv)
    prov = json.loads(out)["provenance"]
    assert prov["command"] == ["afmjax", *argv]
    assert json.loads(Image.open(tmp_path / "t.png").text["afmjax provenance"]) == prov
    assert prov["params"]["Q"] == [250.0] and prov["settings"]["dt_s"] == 1e-9
    assert {"afmjax", "jax", "numpy", "python"} <= set(prov["versions"]) and prov["machine"]["cpu_count"] >= 1


def test_dry_run_estimates_without_running(capsys):
    code, out, _ = _run(capsys, ["image", "--dry-run", "--json"])
    est = json.loads(out)["dry_run"]
    # in order (the default): one trajectory through 4 lines' traces and retraces, each > 1e6 steps
    assert code == 0 and est["trajectories"] == 1 and est["steps"] > 8e6 and 0 < est["memory_bytes"] < 2**30
    code, out, _ = _run(capsys, ["image", "--order", "independent", "--dry-run", "--json"])
    assert code == 0 and json.loads(out)["dry_run"]["trajectories"] == 4


def test_a_run_that_cannot_fit_is_refused_naming_the_flags(capsys, monkeypatch):
    import afmjax.estimate

    monkeypatch.setattr(afmjax.estimate, "available_memory", lambda: 10_000_000)  # a 10 MB machine
    code, _, err = _run(capsys, ["image", "--lines", "64", "--order", "independent", "--quiet"])
    assert code == 2 and "--lines/--pixels" in err and "GiB free" in err


def test_presets_are_shown_in_the_units_users_read(capsys):
    code, out, _ = _run(capsys, ["presets"])
    assert code == 0
    tapping = out.split("tapping:", 1)[1].split("thesis-bimodal:", 1)[0]
    assert "base height: 45 nm above the surface" in tapping
    assert "resonance f                  285 kHz" in tapping and "stiffness k                  42 N/m" in tapping
    assert "sample modulus               165 GPa" in tapping


def test_profile_csv_with_header_and_a_units_check(capsys, tmp_path):
    good = tmp_path / "p.csv"
    good.write_text("x_m,h_m\n0,0\n1e-6,5e-9\n")
    code, _, err = _run(capsys, ["simulate", "--surface", f"profile:{good}", "--dry-run"])
    assert code == 0, err
    nm = tmp_path / "nm.csv"
    nm.write_text("x,h\n0,0\n1000,5\n")
    code, _, err = _run(capsys, ["simulate", "--surface", f"profile:{nm}", "--dry-run"])
    assert code == 2 and "metres" in err and "1e-9" in err


def test_long_commands_show_a_progress_bar_on_stderr_only(capsys):
    code = main(["simulate", "--periods", "4", "--window", "2", "--json"])
    cap = capsys.readouterr()
    assert code == 0 and "simulate: 100%" in cap.err and "step" in cap.err
    json.loads(cap.out)  # stdout holds the result alone


def test_one_pixel_lines_fit_in_memory(capsys):
    # a pixel of a slow scan used to be one record, one chunk of ~1e8 states: 98 GB
    code, out, _ = _run(capsys, ["image", "--pixels", "1", "--scan-speed-um-s", "10", "--dry-run", "--json"])
    assert code == 0 and json.loads(out)["dry_run"]["memory_bytes"] < 2**28


def test_sweep_heat_map_cells_cover_every_grid_point():
    from tuning.plots import _log_edges

    centres = np.geomspace(1e3, 1e6, 4)
    edges = _log_edges(centres)
    assert edges.size == 5 and np.all(edges[:-1] < centres) and np.all(centres < edges[1:])
    assert np.allclose(edges[1:-1], np.sqrt(centres[1:] * centres[:-1]))  # geometric midpoints
