"""A tuning problem of the user's own: their cantilever (``--set``, ``--params FILE``, a thermal
tune's output), set-point, scan and calibration shapes at their sizes."""

import json

import numpy as np
import pytest

import afmjax as aj
import tuning
from tuning.calibration import calibration_surface, parse_spec
from tuning.cli import main
from tuning.cli.options import split_surfaces

SOFT = {"k": 2.0, "f": 70e3, "Q": 200.0, "drive_frequency": 70e3, "drive_amplitude": 20e-9}


def test_params_file_toml_json_and_thermal_tune(tmp_path):
    base = aj.get_preset("tapping").params
    toml = tmp_path / "lever.toml"
    toml.write_text("[params]\n" + "\n".join(f"{k} = {v!r}" for k, v in SOFT.items()) + '\nforce_model = "hertz"\n')
    p = aj.params.read_params(str(toml), base)
    assert float(p.k[0]) == 2.0 and float(p.f[0]) == 70e3 and float(p.Q[0]) == 200.0 and p.force_model == "hertz"
    assert float(p.drive_amplitude[0]) == 20e-9 and float(p.R) == float(base.R)  # the rest is the base's
    js = tmp_path / "lever.json"
    js.write_text(json.dumps(SOFT))
    assert aj.params_to_dict(aj.params.read_params(str(js), base)) == aj.params_to_dict(
        aj.params.read_params(str(toml), aj.replace(base, force_model="dmt"))
    ) | {"force_model": "dmt"}
    thermal = tmp_path / "thermal.json"
    fit = {"frequency_hz": 284.9e3, "quality_factor": 98.0, "stiffness_n_m": 41.0, "variance_nm2": 1e-4}
    thermal.write_text(json.dumps({"preset": "tapping", "temperature_k": 300.0, "modes": [fit]}))
    t = aj.params.read_params(str(thermal), base)
    assert (float(t.f[0]), float(t.Q[0]), float(t.k[0])) == (284.9e3, 98.0, 41.0)


@pytest.mark.parametrize(
    "text, name",
    [
        ("[params]\nstiffness = 2\n", "--params field"),  # not a field
        ("[params]\nQ = -3\n", "Q"),  # out of range
        ("[params\nQ = 3\n", "--params"),  # not TOML
    ],
)
def test_bad_params_file_names_what_is_wrong(tmp_path, text, name):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(aj.ParameterError) as err:
        aj.params.read_params(str(path), aj.get_preset("tapping").params)
    assert err.value.name.startswith(name)


def test_calibration_shapes_at_the_users_sizes():
    L = 2.0e-6
    sq = calibration_surface("square:3,0.3", L, 1e-3)
    x, h = np.asarray(sq.table_x), np.asarray(sq.table_h)
    rises = x[1:][(np.diff(h) > 0)]  # the segments that climb end at the top of each rising edge
    assert np.allclose(np.max(h), 3e-9) and np.allclose(np.diff(rises), 0.3e-6)
    assert rises[0] == pytest.approx(0.1 * L + 0.01 * 0.3e-6)
    assert np.max(np.asarray(calibration_surface("step:2", L, 1e-3).table_h)) == pytest.approx(2e-9)
    assert np.max(np.asarray(calibration_surface("ramp:4", L, 1e-3).table_h)) == pytest.approx(4e-9)
    sine = calibration_surface("sine:2,0.5", L, 1e-3)
    s = np.asarray(aj.surfaces.height(sine, np.array([0.1 * L + 0.25e-6, 0.1 * L + 0.5e-6])))
    assert s == pytest.approx([2e-9, 0.0], abs=1e-15)
    for bad in ("square:3", "square:-1,0.2", "blob", "ramp:1,2", "square:3,5"):
        with pytest.raises(aj.ParameterError):
            calibration_surface(bad, L, 1e-3)
    assert parse_spec("profile:a.csv") == ("profile", ("a.csv",))
    assert split_surfaces("square:5,0.5,flat,ramp:4,step") == ("square:5,0.5", "flat", "ramp:4", "step")


def test_a_lever_that_is_not_a_preset_prepares_and_records(tmp_path):
    params = aj.apply_overrides(aj.get_preset("tapping").params, [(k, None, [v]) for k, v in SOFT.items()])
    x = np.linspace(0.0, 1e-6, 5)
    own = aj.profile(x, np.array([0.0, 0.0, 2e-9, 2e-9, 0.0]))
    problem = tuning.make_problem(params=params, surfaces=["square:2,0.2", own], periods=8.0, warm_periods=50.0)
    prep = tuning.prepare(problem)
    assert float(prep.params.k[0]) == 2.0 and prep.surfaces.table_x.shape[0] == 2
    record = tuning.problem_dict(problem)
    assert record["params"]["k"] == [2.0] and record["surfaces"][0] == "square:2,0.2"
    assert record["surfaces"][1].startswith("surface1:")
    json.dumps(record)
    with pytest.raises(aj.ParameterError):
        tuning.make_problem(surfaces=[aj.flat(0.0)])  # not a profile: cannot stack with the others


@pytest.mark.slow  # a whole CLI tune compiled from nothing: 141 s of a cold default suite's 1034 s
def test_cli_tunes_the_users_lever(tmp_path, capsys):
    lever = tmp_path / "lever.toml"
    lever.write_text("\n".join(f"{k} = {v!r}" for k, v in SOFT.items()))
    argv = [
        "tune",
        "--params",
        str(lever),
        "--set",
        "Q=250",
        "--setpoint",
        "0.8",
        "--scan-speed-um-s",
        "500",
        "--line-um",
        "1.5",
        "--surfaces",
        "flat,square:3,0.3",
        "--dry-run",
        "--json",
    ]
    assert main(argv) == 0
    assert "judged_evaluation" in json.loads(capsys.readouterr().out)["dry_run"]
    for bad, flag in (
        (["--surfaces", "square:x"], "surfaces"),
        (["--params", str(tmp_path / "none.toml")], "--params"),
        (["--set", "base=1e-8"], "--set"),
        (["--setpoint", "1.2"], "--setpoint"),
    ):
        assert main(["tune", *bad, "--dry-run"]) == 2
        assert flag in capsys.readouterr().err


def test_zn_step_experiment_scales_with_the_amplitude_time_constant():
    """ZN's step experiment must hold about three P-loop cycles after the step, and the cycle
    scales with the amplitude's time constant 2Q/w: `tapping` (Q 100) keeps its 600 periods, a
    Q 200 lever gets twice that, a long tracking run its own length."""
    from types import SimpleNamespace

    from tuning.baselines import _step_periods

    def prep(q, periods):
        return SimpleNamespace(problem=SimpleNamespace(periods=periods), params=SimpleNamespace(Q=np.array([q])))

    assert _step_periods(prep(100.0, 300.0)) == 600.0
    assert _step_periods(prep(200.0, 300.0)) == 1200.0
    assert _step_periods(prep(2.2, 900.0)) == 900.0
