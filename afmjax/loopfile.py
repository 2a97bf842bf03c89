"""A feedback loop as a file: what `afmjax tune --out` picks, and `simulate` / `image --loop` run.

A TOML file of three tables: ``[loop]`` the controller and detector (`make_control`'s keywords,
SI: gains ``kp`` [-], ``ki`` [1/s], ``kii`` [1/s^2], ``kd`` [s], ``setpoint`` A_r / A_f,
``lockin_bandwidth`` [Hz], ..., and with ``feedforward = true`` the line-to-line feedforward's
``ff_gain`` [-], ``ff_lead`` [s], ``ff_bandwidth`` [Hz]; with ``adapt = true`` the self-retuning
gains' tall set ``kp_tall``, ``ki_tall``, ``ff_gain_tall`` and ``adapt_height`` [m],
``adapt_width``, `afmjax.adaptation`); ``[instrument]`` the preset it was tuned on and its Q-control
(``q_effective``, absent: off; ``drive_limit``); ``[params]`` the instrument's parameter
fields that differ from the preset's (SI, as ``--set`` takes them).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from .errors import ParameterError
from .loop import Control, LoopSpec, make_control
from .params import NUMERIC_FIELDS, Params, apply_overrides, params_to_dict
from .qcontrol import DRIVE_LIMIT, q_controlled

__all__ = ["LoopFile", "write_loop", "read_loop", "loop_instrument", "LOOP_KEYS"]

# the [loop] keys: make_control's keywords that a file may set
LOOP_KEYS = (
    "form",
    "kp",
    "ki",
    "kii",
    "kd",
    "setpoint",
    "estimator",
    "lockin_bandwidth",
    "lockin_order",
    "derivative_tau",
    "b_min",
    "b_max",
    "anti_windup",
    "every",
    "kp2",
    "ki2",
    "kii2",
    "kd2",
    "loss_ratio",
    "piezo_frequency",
    "piezo_damping",
    "feedforward",
    "ff_gain",
    "ff_lead",
    "ff_bandwidth",
    "adapt",
    "kp_tall",
    "ki_tall",
    "ff_gain_tall",
    "adapt_height",
    "adapt_width",
)
_ADAPT_KEYS = ("kp_tall", "ki_tall", "ff_gain_tall", "adapt_height", "adapt_width")


class LoopFile(NamedTuple):
    """A loop file's content: ``loop`` {make_control keyword: value}, ``preset`` (or None),
    ``params`` {Params field: value} the instrument's changed fields, ``q_effective`` (None: no
    Q-control), ``drive_limit``."""

    loop: dict
    preset: str | None
    params: dict
    q_effective: float | None
    drive_limit: float | None


def write_loop(
    path: str,
    control: Control,
    spec: LoopSpec,
    *,
    preset: str | None = None,
    params: Params | None = None,
    base: Params | None = None,
    q_effective: float | None = None,
    drive_limit: float | None = DRIVE_LIMIT,
    comment: str = "",
) -> None:
    """Write the loop ``control`` / ``spec`` to the TOML file ``path``, with the instrument: the
    fields of ``params`` (before Q-control) that differ from ``base`` (the preset's), and
    Q-control at ``q_effective`` with its ``drive_limit``. ``comment``: a first line saying
    where the loop came from."""
    import tomli_w

    loop = {"form": spec.form, "estimator": spec.estimator, "lockin_order": spec.lockin_order}
    loop |= {"anti_windup": spec.anti_windup, "every": spec.every}
    if spec.feedforward:
        loop["feedforward"] = True
    if spec.adapt:
        loop["adapt"] = True
    for f in dataclasses.fields(Control):
        if f.name not in LOOP_KEYS or (f.name in _ADAPT_KEYS and not spec.adapt):
            continue
        if spec.feedforward or not f.name.startswith("ff_"):
            loop[f.name] = float(np.asarray(getattr(control, f.name)))
    instrument = {} if preset is None else {"preset": preset}
    if q_effective is not None:
        instrument["q_effective"] = float(q_effective)
        if drive_limit is not None:
            instrument["drive_limit"] = float(drive_limit)
    changed = {}
    if params is not None:
        mine = params_to_dict(params)
        theirs = params_to_dict(base) if base is not None else {}
        keys = NUMERIC_FIELDS + ("force_model",)
        changed = {k: v for k, v in mine.items() if k in keys and theirs.get(k) != v}
    text = tomli_w.dumps({"loop": loop, "instrument": instrument, "params": changed})
    with open(path, "w") as fh:
        if comment:
            fh.write(f"# {comment}\n")
        fh.write(text)


def read_loop(path: str, *, flag: str = "--loop") -> LoopFile:
    """The loop file ``path`` (`write_loop`'s layout); bad content is a `ParameterError` naming
    ``flag`` and the key."""
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib
    try:
        with open(path, "rb") as fh:
            data = tomllib.loads(fh.read().decode())
    except OSError as exc:
        raise ParameterError(flag, path, f"a readable loop file ({exc.strerror})") from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ParameterError(flag, path, f"a TOML loop file ({exc})") from None
    loop = data.get("loop")
    if not isinstance(loop, dict) or "form" not in loop:
        raise ParameterError(flag, path, "a [loop] table with the controller's form (afmjax tune --out writes one)")
    for key in loop:
        if key not in LOOP_KEYS:
            raise ParameterError(f"{flag} [loop] key", key, f"one of {', '.join(LOOP_KEYS)}")
    instrument = data.get("instrument", {})
    for key in instrument:
        if key not in ("preset", "q_effective", "drive_limit"):
            raise ParameterError(f"{flag} [instrument] key", key, "preset, q_effective or drive_limit")
    params = data.get("params", {})
    if not isinstance(params, dict):
        raise ParameterError(f"{flag} [params]", params, "a table of parameter fields")
    make_control(**{k: v for k, v in loop.items()})  # checks every value, naming it
    q = instrument.get("q_effective")
    if q is not None and not (isinstance(q, (int, float)) and np.isfinite(q) and q > 0):
        raise ParameterError(f"{flag} q_effective", q, "an effective quality factor > 0")
    return LoopFile(dict(loop), instrument.get("preset"), dict(params), q, instrument.get("drive_limit"))


def loop_instrument(loop: LoopFile, params: Params, *, path: str = "", flag: str = "--loop") -> tuple:
    """(params, Control, LoopSpec) to run ``loop`` on ``params``: its changed fields applied, its
    Q-control switched on (the drive raised so that A_f stays, `q_controlled`) and the loop told
    A_f (`Control.free_amplitude`)."""
    if loop.params:
        overrides = [
            (k, None, v if isinstance(v, str) else [float(x) for x in np.atleast_1d(v)]) for k, v in loop.params.items()
        ]
        try:
            params = apply_overrides(params, overrides)
        except ParameterError as exc:
            raise ParameterError(f"{flag} [params]", path, str(exc)) from None
    control, spec = make_control(**loop.loop)
    if loop.q_effective is not None:
        plain = params
        params = q_controlled(plain, float(loop.q_effective), drive_limit=loop.drive_limit)
        control = dataclasses.replace(control, free_amplitude=float(np.asarray(plain.drive_amplitude)[0]))
    return params, control, spec
