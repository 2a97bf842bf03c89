"""The command line's noise: `afmjax thermal` and `simulate --temperature/--seed`."""

import json

import numpy as np
import pytest

import afmjax as aj
from afmjax.cli import main


def test_thermal_json_and_plot(capsys, tmp_path):
    plot = tmp_path / "thermal.png"
    code = main(
        [
            "thermal",
            "--preset",
            "tapping",
            "--trajectories",
            "16",
            "--segments",
            "2",
            "--batch",
            "16",
            "--json",
            "--quiet",
            "--plot",
            str(plot),
        ]
    )
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["segments"] == 32 and out["temperature_k"] == 300.0 and "provenance" in out
    (mode,) = out["modes"]
    assert set(mode) == {"frequency_hz", "quality_factor", "stiffness_n_m", "variance_nm2"}
    p = aj.get_preset("tapping").params
    # 32 Welch segments: Q and k scatter ~4 % (measured over seeds at 128-2048 segments, scaled):
    # 20 % is five of that; the frequency is fixed far better (1e-4 dispersion, ~1e-3 scatter)
    assert mode["frequency_hz"] == pytest.approx(float(p.f[0]), rel=1e-2)
    assert mode["stiffness_n_m"] == pytest.approx(float(p.k[0]), rel=0.2)
    assert mode["quality_factor"] == pytest.approx(float(p.Q[0]), rel=0.2)
    assert plot.stat().st_size > 0


@pytest.mark.parametrize(
    "args, name",
    [
        (["thermal", "--temperature", "0"], "--temperature"),
        (["thermal", "--segments", "0"], "--segments"),
        (["thermal", "--detector-noise-fm", "-1"], "--detector-noise-fm"),
        (["simulate", "--temperature", "-5", "--periods", "1"], "temperature"),
        (["simulate", "--set", "eta=-1", "--periods", "1"], "eta"),
        (["image", "--temperature", "-5"], "temperature"),  # images take the noise; a negative one is refused
        (
            [
                "dynamics",
                "approach",
                "--from-nm",
                "50",
                "--to-nm",
                "40",
                "--step-nm",
                "5",
                "--set",
                "detector_noise=1e-14",
            ],
            "detector_noise",
        ),
    ],
)
def test_bad_noise_input_exits_2(capsys, args, name):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert name in err and "Traceback" not in err


def test_simulate_with_temperature_and_seed(capsys):
    base = ["simulate", "--preset", "thesis-single", "--periods", "2", "--window", "1", "--json", "--quiet"]
    outs = []
    for extra in ([], ["--temperature", "300"], ["--temperature", "300", "--seed", "1"]):
        assert main(base + extra) == 0
        outs.append(json.loads(capsys.readouterr().out))
    quiet, hot, other = outs
    assert quiet["noise"] == [] and quiet["seed"] is None
    assert hot["noise"] == ["thermal"] and hot["seed"] == 0 and other["seed"] == 1
    assert hot["provenance"]["params"]["temperature"] == 300.0
    # the thermal force moves the orbit (~0.01 nm of thermal motion against 50 nm): the numbers
    # change with the seed, not by much
    assert hot["mean_deflection_nm"] != other["mean_deflection_nm"]
    assert hot["mean_deflection_nm"] == pytest.approx(quiet["mean_deflection_nm"], abs=0.5)


def test_image_seeds_are_each_seeds_own_image_and_their_means(capsys):
    flags = ["image", "--sample", "grating", "--size-um", "0.1", "--lines", "2", "--pixels", "8"]
    flags += ["--warm-periods", "200", "--temperature", "300", "--json", "--quiet"]
    assert main(flags + ["--seeds", "2", "--seed", "5"]) == 0
    out = json.loads(capsys.readouterr().out)
    seeds = out["per_seed"]
    assert [r["seed"] for r in seeds] == [5, 6] and out["seeds"] == 2
    assert seeds[0]["topography_rmse_nm"] != seeds[1]["topography_rmse_nm"]  # two noise histories
    for k in ("topography_rmse_nm", "probe_loss_fraction", "sample_aj_per_period"):
        assert out[k] == pytest.approx(np.mean([r[k] for r in seeds]), rel=1e-12)
    assert main(flags + ["--seed", "6"]) == 0  # the second seed imaged alone: the very same image
    alone = json.loads(capsys.readouterr().out)
    assert alone["topography_rmse_nm"] == seeds[1]["topography_rmse_nm"] and alone["per_seed"] is None
    assert main(["image", "--seeds", "2", "--quiet"]) == 2  # quiet: every seed would image alike
    assert "--seeds" in capsys.readouterr().err
    assert main(["image", "--seeds", "0", "--temperature", "300", "--quiet"]) == 2
