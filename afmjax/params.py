"""Physical parameters of the cantilever, its drive and the tip-sample interaction (SI units).

`Params` is an immutable pytree: every numeric field is a leaf, so `jit`, `vmap` and `grad`
apply to any of them. Only the force law is static. Per-mode fields have shape (N,), per-tone
fields shape (K,), with 1 <= K <= N; tone k is calibrated on mode k (its "own" mode).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re

import jax
import numpy as np

from .errors import ParameterError

__all__ = [
    "Params",
    "FORCE_MODELS",
    "MODE_FIELDS",
    "TONE_FIELDS",
    "SCALAR_FIELDS",
    "validate_params",
    "replace",
    "apply_overrides",
    "parse_override",
    "params_to_dict",
    "read_params",
    "modal_mass",
]

FORCE_MODELS = ("dmt", "hertz", "vdw")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Params:
    """Cantilever, drive and interaction parameters, all SI.

    Per mode (shape (N,)): ``k`` stiffness [N/m], ``f`` resonance frequency [Hz], ``Q``
    quality factor [-]. The modal mass is ``k / (2 pi f)^2`` (see `modal_mass`).

    Per drive tone (shape (K,)): ``drive_frequency`` [Hz]; ``drive_amplitude`` [m], the free
    amplitude that the tone produces on its own mode (tone k on mode k): the force is
    ``m_k A_k |w_k^2 - w_d^2 + i w_k w_d / Q_k|``, which is eq. 3.3 for one mode and
    ``k_i A_0i / Q_i`` of eq. 3.5 at resonance; ``drive_phase`` [rad], the waveform is
    ``sin(2 pi f t + drive_phase)`` (0: sine as eq. 3.3; pi/2: cosine as eq. 3.5). Every tone
    acts on every mode.

    Interaction: ``H`` Hamaker constant [J], ``R`` tip radius [m], ``a0`` intermolecular
    distance [m], ``E_tip``, ``E_sample`` Young's moduli [Pa], ``nu_tip``, ``nu_sample``
    Poisson ratios [-], ``restitution`` r of the impact law eq. 3.2 [-],
    ``contact_time`` duration of one smooth-mode penalty contact [s].

    ``base`` is the fixed base height b [m] (z and b point away from the sample).
    ``q_gain`` G [-]: Q-control, an extra drive force -G m_1 w_1 z'(t - ``q_delay``) on the
    delayed tip velocity; without delay it sets mode 1's effective quality factor to
    Q_1 / (1 + G Q_1) (0: off). ``q_delay`` tau [s]: the feedback's delay line, realised as Q-control
    electronics do, as a phase shift at the first drive tone w_d: z'(t - tau) = z' cos(w_d tau)
    + w_d z sin(w_d tau), exact for the oscillation at that tone.
    ``eta`` [Pa s]: the sample's viscosity in the Kelvin-Voigt contact, a force
    -eta sqrt(R (a0 - l)) dl/dt inside contact (l < a0) beside the repulsion (0: elastic).
    ``temperature`` T [K]: a thermal force on every mode of one-sided spectral density
    4 k_B T m_i w_i / Q_i (fluctuation-dissipation; 0: none). ``detector_noise`` [m/sqrt(Hz)]:
    white noise of that one-sided density added to the deflection the feedback loop reads (not to
    the motion). Both need a random key (`afmjax.simulate`'s ``key``).
    ``force_model`` (static) is one of ``FORCE_MODELS``.
    """

    k: np.ndarray
    f: np.ndarray
    Q: np.ndarray
    drive_frequency: np.ndarray
    drive_amplitude: np.ndarray
    drive_phase: np.ndarray
    H: float
    R: float
    a0: float
    E_tip: float
    nu_tip: float
    E_sample: float
    nu_sample: float
    restitution: float
    contact_time: float
    base: float
    q_gain: float = 0.0
    q_delay: float = 0.0
    eta: float = 0.0
    temperature: float = 0.0
    detector_noise: float = 0.0
    force_model: str = dataclasses.field(default="dmt", metadata=dict(static=True))

    @property
    def n_modes(self) -> int:
        return int(np.shape(self.k)[0])

    @property
    def n_tones(self) -> int:
        return int(np.shape(self.drive_frequency)[0])


MODE_FIELDS = ("k", "f", "Q")
TONE_FIELDS = ("drive_frequency", "drive_amplitude", "drive_phase")
SCALAR_FIELDS = (
    "H",
    "R",
    "a0",
    "E_tip",
    "nu_tip",
    "E_sample",
    "nu_sample",
    "restitution",
    "contact_time",
    "base",
    "q_gain",
    "q_delay",
    "eta",
    "temperature",
    "detector_noise",
)
NUMERIC_FIELDS = MODE_FIELDS + TONE_FIELDS + SCALAR_FIELDS


def modal_mass(params: Params):
    """Modal masses m_i = k_i / (2 pi f_i)^2 [kg], so each mode resonates at f_i."""
    return params.k / (2.0 * math.pi * params.f) ** 2


def replace(params: Params, **changes) -> Params:
    """A copy of ``params`` with fields changed (no validation: call `validate_params`)."""
    return dataclasses.replace(params, **changes)


def _finite(name, value):
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ParameterError(name, _show(value), "must be finite (no NaN or infinity)")
    return arr


def _show(value):
    arr = np.asarray(value, dtype=float)
    return float(arr) if arr.ndim == 0 else arr.tolist()


def validate_params(params: Params) -> Params:
    """Check ranges and shapes; return ``params`` with float64 numpy leaves.

    Raises `ParameterError` naming the first offending field.
    """
    if params.force_model not in FORCE_MODELS:
        raise ParameterError("force_model", params.force_model, f"one of {', '.join(FORCE_MODELS)}")
    out = {}
    n = None
    for name in MODE_FIELDS:
        arr = np.atleast_1d(_finite(name, getattr(params, name)))
        if arr.ndim != 1 or arr.size == 0:
            raise ParameterError(name, _show(arr), "a list with one value per mode")
        if n is None:
            n = arr.size
        elif arr.size != n:
            raise ParameterError(name, _show(arr), f"{n} values, one per mode (as k)")
        if np.any(arr <= 0):
            raise ParameterError(name, _show(arr), "every value must be > 0")
        out[name] = arr
    kt = None
    for name in TONE_FIELDS:
        arr = np.atleast_1d(_finite(name, getattr(params, name)))
        if kt is None:
            kt = arr.size
            if not 1 <= kt <= n:
                raise ParameterError(name, _show(arr), f"between 1 and {n} tones (one per mode at most)")
        elif arr.size != kt:
            raise ParameterError(name, _show(arr), f"{kt} values, one per drive tone")
        out[name] = arr
    if np.any(out["drive_frequency"] <= 0):
        raise ParameterError("drive_frequency", _show(out["drive_frequency"]), "every value must be > 0")
    if np.any(out["drive_amplitude"] < 0):
        raise ParameterError("drive_amplitude", _show(out["drive_amplitude"]), "every value must be >= 0")
    for name in SCALAR_FIELDS:
        arr = _finite(name, getattr(params, name))
        if arr.ndim != 0:
            raise ParameterError(name, _show(arr), "a single number")
        out[name] = float(arr)
    positive = ("R", "a0", "E_tip", "E_sample", "contact_time")
    for name in positive:
        if out[name] <= 0:
            raise ParameterError(name, out[name], "must be > 0")
    if out["H"] < 0:
        raise ParameterError("H", out["H"], "must be >= 0")
    for name in ("nu_tip", "nu_sample"):
        if not -1.0 < out[name] < 0.5 + 1e-12:
            raise ParameterError(name, out[name], "a Poisson ratio in (-1, 0.5]")
    if not 0.0 <= out["restitution"] <= 1.0:
        raise ParameterError("restitution", out["restitution"], "must lie in [0, 1]")
    for name, unit in (("eta", "Pa s"), ("temperature", "K"), ("detector_noise", "m/sqrt(Hz)")):
        if out[name] < 0:
            raise ParameterError(name, out[name], f"must be >= 0 {unit} (0: off)")
    if not out["q_delay"] >= 0:
        raise ParameterError("q_delay", out["q_delay"], "a delay >= 0 s")
    if not 1.0 + out["q_gain"] * out["Q"][0] > 0:
        raise ParameterError("q_gain", out["q_gain"], f"> -1/Q_1 = {-1 / out['Q'][0]:.4g} (a positive effective Q)")
    return Params(**out, force_model=params.force_model)


def params_to_dict(params: Params) -> dict:
    """Every field under the name `--set` takes, in SI (lists for per-mode/per-tone fields)."""
    d = {}
    for name in NUMERIC_FIELDS:
        d[name] = _show(getattr(params, name))
    d["force_model"] = params.force_model
    d["mass"] = _show(modal_mass(params))
    return d


_OVERRIDE = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(?:\[(\d+)\])?\s*=\s*(.*?)\s*$")


def parse_override(text: str):
    """Parse ``FIELD=VALUE``, ``FIELD=V1,V2`` or ``FIELD[i]=VALUE`` into (field, index, value)."""
    m = _OVERRIDE.match(text)
    if not m:
        raise ParameterError("--set", text, "FIELD=VALUE, FIELD=V1,V2 or FIELD[i]=VALUE")
    name, index, raw = m.group(1), m.group(2), m.group(3)
    if name == "force_model":
        return name, None, raw
    try:
        values = [float(v) for v in raw.split(",")]
    except ValueError:
        raise ParameterError(name, raw, "a number or comma-separated numbers (SI units)") from None
    return name, (int(index) if index is not None else None), values


def apply_overrides(params: Params, overrides) -> Params:
    """Apply `--set` style overrides (strings or parsed tuples) and validate the result.

    A per-mode or per-tone field given as a list replaces the whole field (changing N or K);
    ``FIELD[i]=V`` changes one entry. Unknown fields raise `ParameterError`.
    """
    changes = {}
    for item in overrides:
        name, index, values = parse_override(item) if isinstance(item, str) else item
        if name == "force_model":
            changes[name] = values
            continue
        if name not in NUMERIC_FIELDS:
            allowed = ", ".join(NUMERIC_FIELDS + ("force_model",))
            raise ParameterError("--set field", name, f"one of {allowed}")
        current = changes.get(name, getattr(params, name))
        if name in SCALAR_FIELDS:
            if index is not None or len(values) != 1:
                raise ParameterError(name, values, "a single number")
            changes[name] = values[0]
        elif index is None:
            changes[name] = np.asarray(values, dtype=float)
        else:
            arr = np.array(np.atleast_1d(current), dtype=float)
            if index >= arr.size or len(values) != 1:
                raise ParameterError(f"{name}[{index}]", values, f"index below {arr.size}, one number")
            arr[index] = values[0]
            changes[name] = arr
    return validate_params(replace(params, **changes))


# `afmjax thermal --json`: each fitted mode's keys, and the Params field it gives
_THERMAL_FIELDS = (("frequency_hz", "f"), ("quality_factor", "Q"), ("stiffness_n_m", "k"))


def read_params(path: str, params: Params, *, flag: str = "--params") -> Params:
    """``params`` with the fields of a parameter file (SI, validated).

    The file is TOML (``.toml``) or JSON: ``{FIELD: number or list}`` at the top level or under
    ``params`` (the fields of `Params`, as ``--set`` takes them; ``force_model`` a string), or
    the output of ``afmjax thermal --json``, whose fitted modes give ``f``, ``Q`` and ``k``, so
    that a thermal tune's calibration goes straight in.

    Args:
        path: the file.
        params: the parameters the file's fields replace (a preset's, say).
        flag: the name bad input is reported under.

    Raises:
        ParameterError: the file is unreadable, not TOML or JSON, or names an unknown field or
            a value out of range.
    """
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except OSError as exc:
        raise ParameterError(flag, path, f"a readable TOML or JSON file ({exc.strerror})") from None
    data = _parse_file(raw, path, flag)
    if isinstance(data.get("params"), dict):
        data = data["params"]
    if isinstance(data.get("modes"), list):  # a thermal tune
        modes = data["modes"]
        try:
            fields = {field: [float(m[key]) for m in modes] for key, field in _THERMAL_FIELDS}
        except (KeyError, TypeError, ValueError):
            raise ParameterError(
                flag,
                path,
                "a thermal tune's modes with frequency_hz, quality_factor and stiffness_n_m (afmjax thermal --json)",
            ) from None
        data = fields
    overrides = []
    for name, value in data.items():
        if name not in NUMERIC_FIELDS + ("force_model",):
            raise ParameterError(
                f"{flag} field", name, f"a Params field: one of {', '.join(NUMERIC_FIELDS)}, force_model"
            )
        if name == "force_model":
            overrides.append((name, None, str(value)))
            continue
        try:
            values = [float(v) for v in np.atleast_1d(np.asarray(value, dtype=float)).ravel()]
        except (TypeError, ValueError):
            raise ParameterError(f"{flag} {name}", value, "a number or a list of numbers (SI)") from None
        overrides.append((name, None, values))
    return apply_overrides(params, overrides)


def _parse_file(raw: bytes, path: str, flag: str) -> dict:
    if path.lower().endswith(".toml"):
        try:
            import tomllib
        except ImportError:  # Python 3.10
            import tomli as tomllib
        try:
            data = tomllib.loads(raw.decode())
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise ParameterError(flag, path, f"a TOML file of parameter fields ({exc})") from None
    else:
        try:
            data = json.loads(raw)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ParameterError(flag, path, f"a JSON (or .toml) file of parameter fields ({exc})") from None
    if not isinstance(data, dict):
        raise ParameterError(flag, path, "a table of parameter fields")
    return data
