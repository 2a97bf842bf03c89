"""The Z feedback loop inside the scan: estimator -> controller -> base height b.

`Control` holds the numeric loop settings (SI, a pytree: gains can be traced, vmapped and
differentiated); `LoopSpec` the static choices. Each step the estimator reads the tip deflection
at the start of the step and the controller (every ``every`` steps, zero-order hold between)
sets the base for the next step: one sample of delay, as in a digital controller. The loop's
state rides at the end of the packed state vector:
[b, int Ki e, int Kii e, int int Kii e, filtered A, 3 integral compensations, probe lost,
(piezo command, rate,) (feedback output,) estimator state..., (reference lock-in state...)].

Feedforward (`LoopSpec.feedforward`): the base command is the controller's output plus a profile
u(t) over the line (`afmjax.feedforward.Profile`, passed to ``simulate(..., feedforward=...)``),
read at the time the command takes effect; the controller's own output then rides in a slot of
its own. The profile is learned from line to line outside the scan (`afmjax.feedforward.learn`);
a zero profile leaves the loop bit for bit as without it.

Z actuator: with ``piezo_frequency`` > 0 the base follows the controller's command through a
second-order piezo, b'' = w_p^2 (b_cmd - b) - 2 zeta w_p b' (two more slots: command, rate),
stepped like the cantilever (damping at the mid-step rate, closed form); otherwise b = b_cmd.

Hybrid PID (after Coraggio et al. 2018, the seed's ref. [4]): a two-state machine. The probe is
declared lost when the estimated amplitude rises above A_r + loss_ratio (A_f - A_r) (the tip no
longer reaches the sample: the amplitude heads for the free one) and found again below
A_r + loss_ratio (A_f - A_r) / 2 (hysteresis); while lost, the second gain set acts. The state
machine runs at the controller's samples, and a switch is bumpless in every gain: Ki and Kii sit
inside the integrals, and the change of the Kp and Kd terms is moved into the first integral
(`afmjax.controllers`, ``transfer``), so the base does not jump.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import units
from .controllers import FORMS, STATE, Gains, PIDState, gains_for, pid
from .errors import ParameterError
from .estimators import ESTIMATORS, EstimatorInputs, ideal, lockin, peak, sync
from .params import Params

__all__ = [
    "Control",
    "LoopSpec",
    "LoopConsts",
    "make_control",
    "setpoint_nm",
    "free_amplitude_nm",
    "loop_consts",
    "loop_size",
    "loop_init",
    "loop_step",
    "loop_amplitude",
    "measured_amplitude",
    "REFERENCE_BANDWIDTH",
    "loop_shifted_slots",
    "piezo_step",
    "feedback_slot",
    "feedforward_at",
    "FEEDFORWARD_DEFAULTS",
]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Control:
    """Numeric loop settings, SI: ``kp`` [-], ``ki`` [1/s], ``kii`` [1/s^2], ``kd`` [s];
    ``setpoint`` A_r / A_f [-]; ``lockin_bandwidth`` [Hz]; ``derivative_tau`` [s];
    ``b_min``, ``b_max`` actuator range [m]; hybrid PID only: ``kp2``, ``ki2``, ``kii2``, ``kd2``
    the gains while the probe is lost, ``loss_ratio`` the loss threshold [-]; piezo actuator:
    ``piezo_frequency`` [Hz] and ``piezo_damping`` zeta [-] (used when `LoopSpec.piezo`);
    ``free_amplitude`` A_f [m] the set-point ratio and the loss threshold refer to (0: the first
    tone's ``drive_amplitude``, which is the free amplitude unless Q-control changed it, see
    `afmjax.qcontrol`); line-to-line feedforward (`afmjax.feedforward`, used when
    `LoopSpec.feedforward`): ``ff_gain`` the learning gain L [-] (0: nothing learned),
    ``ff_lead`` how far ahead the last line's correction is applied [s] (0: none),
    ``ff_bandwidth`` the corner of the profile's zero-phase low-pass [Hz] (0: unfiltered);
    self-retuning gains (`afmjax.adaptation`, used when `LoopSpec.adapt`): the tall set
    ``kp_tall`` [-], ``ki_tall`` [1/s], ``ff_gain_tall`` [-], the measured line-to-line change
    ``adapt_height`` [m] half way between the sets (0: off) and ``adapt_width`` [-] (log units)."""

    kp: float
    ki: float
    kii: float
    kd: float
    setpoint: float
    lockin_bandwidth: float
    derivative_tau: float
    b_min: float
    b_max: float
    kp2: float = 0.0
    ki2: float = 0.0
    kii2: float = 0.0
    kd2: float = 0.0
    loss_ratio: float = 0.5
    piezo_frequency: float = 0.0
    piezo_damping: float = 0.7
    free_amplitude: float = 0.0
    ff_gain: float = 0.0
    ff_lead: float = 0.0
    ff_bandwidth: float = 0.0
    kp_tall: float = 0.0
    ki_tall: float = 0.0
    ff_gain_tall: float = 0.0
    adapt_height: float = 0.0
    adapt_width: float = 0.5


@dataclasses.dataclass(frozen=True)
class LoopSpec:
    """Static loop choices: controller ``form`` (`controllers.FORMS`), ``estimator``
    (`estimators.ESTIMATORS`), ``lockin_order``, ``anti_windup``, controller sample period
    ``every`` [steps], ``piezo``: second-order actuator dynamics on or off; ``reference``: a
    second, fixed lock-in (`REFERENCE_BANDWIDTH`, `REFERENCE_ORDER`) on the same input, which the
    loop never reads and the window's error sums (ISE, IAE, ITAE, probe loss) are taken from, so
    that loops whose own detectors differ are measured alike; ``feedforward``: line-to-line
    feedforward (`afmjax.feedforward`); ``adapt``: gains scheduled from line to line over the
    measured height (`afmjax.adaptation`, in `afmjax.raster`)."""

    form: str = "pi"
    estimator: str = "lockin"
    lockin_order: int = 2
    anti_windup: bool = True
    every: int = 1
    piezo: bool = False
    reference: bool = False
    feedforward: bool = False
    adapt: bool = False


REFERENCE_BANDWIDTH = 20e3  # [Hz] the reference detector: the default loop's own lock-in
REFERENCE_ORDER = 2
# untuned feedforward, what a user switching it on gets: a fifth of the last line's correction (a
# conservative learning gain: r_{k+1} = (1 - L T) r_k contracts for 0 < L < 2 where the closed
# loop T is ~1, and a post-edge transient read as a height is learned only in part), no lead, the
# profile low-passed at the default lock-in's 20 kHz (what the loop's detector passes anyway)
FEEDFORWARD_DEFAULTS = {"ff_gain": 0.2, "ff_lead": 0.0, "ff_bandwidth": 20e3}


def make_control(
    form: str = "pi",
    *,
    kp: float = 0.0,
    ki: float = 0.0,
    kii: float = 0.0,
    kd: float = 0.0,
    setpoint: float = 0.9,
    estimator: str = "lockin",
    lockin_bandwidth: float = 20e3,
    lockin_order: int = 2,
    derivative_tau: float = 1e-6,
    b_min: float = -1e-6,
    b_max: float = 1e-6,
    anti_windup: bool = True,
    every: int = 1,
    kp2: float = 0.0,
    ki2: float = 0.0,
    kii2: float = 0.0,
    kd2: float = 0.0,
    loss_ratio: float = 0.5,
    piezo_frequency: float = 0.0,
    piezo_damping: float = 0.7,
    free_amplitude: float = 0.0,
    reference: bool = False,
    feedforward: bool = False,
    ff_gain: float | None = None,
    ff_lead: float | None = None,
    ff_bandwidth: float | None = None,
    adapt: bool = False,
    kp_tall: float | None = None,
    ki_tall: float | None = None,
    ff_gain_tall: float | None = None,
    adapt_height: float = 0.0,
    adapt_width: float = 0.5,
) -> tuple[Control, LoopSpec]:
    """The feedback loop: its numeric settings (`Control`, traced, differentiable) and its static
    choices (`LoopSpec`, compiled into the run by ``make_run(..., loop=spec)``).

    Args:
        form: p, pi, pid, pii, piid or hybrid (PIID gains plus a second set ``kp2``..``kd2``
            while the probe is lost).
        kp: proportional gain [-] (base nm per nm of amplitude error).
        ki: integral gain [1/s].
        kii: double-integral gain [1/s^2].
        kd: derivative gain [s], on the filtered measured amplitude.
        setpoint: A_r / A_f, in (0, 1).
        estimator: 'ideal' (b - sigma), 'peak', 'lockin' or 'sync'.
        lockin_bandwidth: the lock-in's low-pass corner [Hz].
        lockin_order: the lock-in's low-pass stages.
        derivative_tau: the derivative's filter time constant [s].
        b_min: the actuator's lower limit of the base [m].
        b_max: the actuator's upper limit [m].
        anti_windup: conditional integration at the limits.
        every: the controller's sample period in steps (zero-order hold between).
        kp2: the hybrid controller's proportional gain while the probe is lost [-].
        ki2: its integral gain [1/s].
        kii2: its double-integral gain [1/s^2].
        kd2: its derivative gain [s].
        loss_ratio: the probe is lost above A_r + ratio (A_f - A_r), in (0, 1).
        piezo_frequency: the Z piezo's resonance [Hz] (0: an ideal actuator).
        piezo_damping: the Z piezo's damping ratio.
        free_amplitude: A_f [m] the loop assumes (0: the drive's, ``params.drive_amplitude[0]``).
        reference: also run the fixed 20 kHz reference lock-in that tuning reads the error from.
        feedforward: add a line-to-line learned profile to the base command (`afmjax.feedforward`).
        ff_gain: the learning gain L [-] (None: `FEEDFORWARD_DEFAULTS` with ``feedforward``, else 0).
        ff_lead: the lead of the learned correction [s] (None: as ``ff_gain``).
        ff_bandwidth: the profile's low-pass corner [Hz], 0 unfiltered (None: as ``ff_gain``).
        adapt: schedule Kp, Ki and the feedforward gain from line to line over how much the
            measured height changed between lines (`afmjax.adaptation`; run by `afmjax.raster`).
        kp_tall: Kp where lines change [-] (None: ``kp``, with ``adapt``).
        ki_tall: Ki where lines change [1/s] (None: ``ki``).
        ff_gain_tall: the feedforward gain where lines change [-] (None: ``ff_gain``).
        adapt_height: the measured change between lines [m] half way between the sets (0: off).
        adapt_width: the schedule's width in natural-log units of that change, > 0.

    Returns:
        (`Control`, `LoopSpec`).

    Raises:
        ParameterError: a setting out of range, named.
    """
    gains_for(form, kp=kp, ki=ki, kii=kii, kd=kd)
    if form == "hybrid":
        gains_for("piid", kp=kp2, ki=ki2, kii=kii2, kd=kd2)
        if not (math.isfinite(loss_ratio) and 0 < loss_ratio < 1):
            raise ParameterError("loss_ratio", loss_ratio, "a fraction of A_f - A_r in (0, 1)")
    elif any(g != 0 for g in (kp2, ki2, kii2, kd2)):
        raise ParameterError("second gain set", (kp2, ki2, kii2, kd2), "only for the hybrid controller")
    if estimator not in ESTIMATORS:
        raise ParameterError("estimator", estimator, f"one of {', '.join(ESTIMATORS)}")
    if not (math.isfinite(setpoint) and 0 < setpoint < 1):
        raise ParameterError("setpoint", setpoint, "a ratio A_r / A_f in (0, 1)")
    for name, value in (("lockin_bandwidth", lockin_bandwidth), ("derivative_tau", derivative_tau)):
        if not (math.isfinite(value) and value > 0):
            raise ParameterError(name, value, "a finite value > 0")
    if not (math.isfinite(b_min) and math.isfinite(b_max) and b_min < b_max):
        raise ParameterError("b_min/b_max", (b_min, b_max), "a finite range with b_min < b_max")
    if not (isinstance(every, int) and every >= 1):
        raise ParameterError("every", every, "a whole number of steps >= 1")
    if not (isinstance(lockin_order, int) and 1 <= lockin_order <= 8):
        raise ParameterError("lockin_order", lockin_order, "an integer from 1 to 8")
    if not (math.isfinite(piezo_frequency) and piezo_frequency >= 0):
        raise ParameterError("piezo_frequency", piezo_frequency, "0 (no actuator dynamics) or a frequency > 0 Hz")
    if not (math.isfinite(piezo_damping) and 0 < piezo_damping <= 2):
        raise ParameterError("piezo_damping", piezo_damping, "a damping ratio in (0, 2]")
    if not (math.isfinite(free_amplitude) and free_amplitude >= 0):
        raise ParameterError("free_amplitude", free_amplitude, "0 (the drive amplitude) or a free amplitude > 0 m")
    ff = {"ff_gain": ff_gain, "ff_lead": ff_lead, "ff_bandwidth": ff_bandwidth}
    for name, value in ff.items():
        if value is None:
            ff[name] = FEEDFORWARD_DEFAULTS[name] if feedforward else 0.0
        elif not (math.isfinite(value) and value >= 0):
            raise ParameterError(name, value, "a finite value >= 0 (0: off)")
        elif value != 0 and not feedforward:
            raise ParameterError(name, value, "0 without feedforward (make_control(..., feedforward=True))")
    tall = _tall_set(adapt, form, kp, ki, ff["ff_gain"], kp_tall, ki_tall, ff_gain_tall, adapt_height, adapt_width)
    if tall[2] != 0 and not feedforward:
        raise ParameterError("ff_gain_tall", tall[2], "0 without feedforward (make_control(..., feedforward=True))")
    control = Control(
        kp,
        ki,
        kii,
        kd,
        setpoint,
        lockin_bandwidth,
        derivative_tau,
        b_min,
        b_max,
        kp2,
        ki2,
        kii2,
        kd2,
        loss_ratio,
        piezo_frequency,
        piezo_damping,
        free_amplitude,
        ff["ff_gain"],
        ff["ff_lead"],
        ff["ff_bandwidth"],
        *tall,
    )
    spec = LoopSpec(
        form,
        estimator,
        lockin_order,
        bool(anti_windup),
        int(every),
        piezo_frequency > 0,
        bool(reference),
        bool(feedforward),
        bool(adapt),
    )
    return control, spec


def _tall_set(adapt, form, kp, ki, ff_gain, kp_tall, ki_tall, ff_gain_tall, adapt_height, adapt_width):
    """(kp_tall, ki_tall, ff_gain_tall, adapt_height, adapt_width), checked."""
    given = {"kp_tall": kp_tall, "ki_tall": ki_tall, "ff_gain_tall": ff_gain_tall}
    if not adapt:
        for name, value in given.items():
            if value is not None and value != 0:
                raise ParameterError(name, value, "0 without self-retuning gains (make_control(..., adapt=True))")
        if adapt_height != 0:
            raise ParameterError("adapt_height", adapt_height, "0 without self-retuning gains (adapt=True)")
        return 0.0, 0.0, 0.0, 0.0, float(adapt_width)
    if form == "hybrid":
        raise ParameterError("adapt", adapt, "False for the hybrid controller (it switches gain sets itself)")
    own = {"kp_tall": kp, "ki_tall": ki, "ff_gain_tall": ff_gain}
    for name, value in given.items():
        value = own[name] if value is None else value
        if not (math.isfinite(value) and value >= 0):
            raise ParameterError(name, value, "a finite gain >= 0")
        if name != "ff_gain_tall" and (value > 0) != (own[name] > 0):
            raise ParameterError(name, value, f"> 0 exactly where {name[:-5]} is (the gains blend geometrically)")
        given[name] = float(value)
    if not (math.isfinite(adapt_height) and adapt_height >= 0):
        raise ParameterError("adapt_height", adapt_height, "a change in height >= 0 m (0: the schedule off)")
    if not (math.isfinite(adapt_width) and adapt_width > 0):
        raise ParameterError("adapt_width", adapt_width, "a width > 0 (natural-log units)")
    return given["kp_tall"], given["ki_tall"], given["ff_gain_tall"], float(adapt_height), float(adapt_width)


class LoopConsts(NamedTuple):
    """The loop in internal units (nm, us)."""

    gains: Gains
    gains_lost: Gains  # hybrid PID: the gains while the probe is lost
    loss_ratio: jnp.ndarray
    setpoint: jnp.ndarray  # A_r [nm]
    bandwidth: jnp.ndarray  # [1/us]
    tau: jnp.ndarray  # [us]
    b_min: jnp.ndarray
    b_max: jnp.ndarray
    b0: jnp.ndarray
    free_amplitude: jnp.ndarray  # A_f [nm]
    piezo_omega: jnp.ndarray  # [rad/us]
    piezo_damping: jnp.ndarray
    reference_bandwidth: jnp.ndarray  # [1/us]
    ff_values: jnp.ndarray | None = None  # the feedforward profile [nm] (LoopSpec.feedforward)
    ff_start: jnp.ndarray | None = None  # its first sample's time [us]
    ff_spacing: jnp.ndarray | None = None  # its sample spacing [us]


def _free_amplitude_m(params: Params, control: Control | None):
    drive = jnp.asarray(params.drive_amplitude)[0]
    if control is None:
        return drive
    return jnp.where(jnp.asarray(control.free_amplitude) > 0, control.free_amplitude, drive)


def free_amplitude_nm(params: Params, control: Control | None = None):
    """A_f [nm] the loop refers to: ``control.free_amplitude`` where set, else the first tone's
    drive amplitude."""
    return _free_amplitude_m(params, control) / units.LENGTH


def setpoint_nm(params: Params, setpoint):
    """The amplitude set-point A_r [nm] of the ratio ``setpoint`` = A_r / A_f (a float, or a
    `Control` whose ``setpoint`` and A_f it reads, see `free_amplitude_nm`)."""
    if isinstance(setpoint, Control):
        return setpoint.setpoint * _free_amplitude_m(params, setpoint) / units.LENGTH
    return setpoint * _free_amplitude_m(params, None) / units.LENGTH


def loop_consts(control: Control, params: Params, dtype, feedforward=None) -> LoopConsts:
    """The loop in internal units; ``feedforward`` an `afmjax.feedforward.Profile` (None: none)."""
    T, L = units.TIME, units.LENGTH
    c = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    ff = ()
    if feedforward is not None:
        ff = (c(feedforward.values / L), c(feedforward.start / T), c(feedforward.spacing / T))
    gains = Gains(c(control.kp), c(control.ki * T), c(control.kii * T**2), c(control.kd / T))
    lost = Gains(c(control.kp2), c(control.ki2 * T), c(control.kii2 * T**2), c(control.kd2 / T))
    a_free = free_amplitude_nm(params, control)
    return LoopConsts(
        gains,
        lost,
        c(control.loss_ratio),
        c(setpoint_nm(params, control)),
        c(control.lockin_bandwidth * T),
        c(control.derivative_tau / T),
        c(control.b_min / L),
        c(control.b_max / L),
        c(params.base / L),
        c(a_free),
        c(2.0 * jnp.pi * control.piezo_frequency * T),
        c(control.piezo_damping),
        c(REFERENCE_BANDWIDTH * T),
        *ff,
    )


def _estimator(spec: LoopSpec, consts: LoopConsts, dt):
    if spec.estimator == "ideal":
        return ideal()
    if spec.estimator == "peak":
        return peak()
    if spec.estimator == "sync":
        return sync()
    return lockin(bandwidth=consts.bandwidth, dt=dt, order=spec.lockin_order)


def _estimator_size(spec: LoopSpec) -> int:
    return {"ideal": 0, "peak": 4, "lockin": 2 * spec.lockin_order, "sync": 8}[spec.estimator]


_HEAD = STATE + 1  # the controller's state (b first), then the probe-lost flag


def feedback_slot(spec: LoopSpec) -> int:
    """The slot of the controller's own output when `LoopSpec.feedforward` (after the piezo's)."""
    return _HEAD + (2 if spec.piezo else 0)


def _est_start(spec: LoopSpec) -> int:
    # the piezo's command and rate follow the head, then the feedback output with feedforward
    return feedback_slot(spec) + (1 if spec.feedforward else 0)


def _reference_start(spec: LoopSpec) -> int:
    return _est_start(spec) + _estimator_size(spec)  # the reference lock-in follows the estimator


def loop_size(spec: LoopSpec) -> int:
    """Slots of the loop state in the packed vector (see the module docstring)."""
    return _reference_start(spec) + (2 * REFERENCE_ORDER if spec.reference else 0)


def _reference(consts: LoopConsts, dt):
    return lockin(bandwidth=consts.reference_bandwidth, dt=dt, order=REFERENCE_ORDER)


def loop_shifted_slots(spec: LoopSpec) -> tuple:
    """Slots that move with the sample when an engaged state is translated vertically: the base,
    the first integral (the controller's output follows it), the piezo command and the feedback
    output."""
    return (0, 1) + ((_HEAD,) if spec.piezo else ()) + ((feedback_slot(spec),) if spec.feedforward else ())


def piezo_step(b, rate, command, omega, damping, dt):
    """One step of b'' = w^2 (command - b) - 2 zeta w b' (kick-drift, damping at the mid-step
    rate in closed form, as the cantilever): returns (b, rate)."""
    rate = rate + dt * (omega**2 * (command - b) - 2.0 * damping * omega * rate) / (1.0 + damping * omega * dt)
    return b + dt * rate, rate


def _controller(spec: LoopSpec, consts: LoopConsts):
    return pid(
        setpoint=consts.setpoint,
        offset=consts.b0,
        limits=(consts.b_min, consts.b_max),
        derivative_tau=consts.tau,
        anti_windup=spec.anti_windup,
        terms=FORMS[spec.form],
    )


def loop_init(spec: LoopSpec, consts: LoopConsts, dt, dtype, *, sigma0=0.0, free_response=None):
    """Loop state at t = 0 as a vector of `loop_size` slots: b = b0, integrators 0, estimator at
    the starting oscillation (``free_response`` = (X, Y) lock-in values of the starting free
    state, or None for rest), ``sigma0`` the sample height under the tip at t = 0."""
    est_state = list(_estimator(spec, consts, dt).init(dtype))
    if spec.estimator == "lockin" and free_response is not None:
        est_state = [jnp.asarray(free_response[i % 2], dtype) for i in range(len(est_state))]
    if spec.estimator == "sync" and free_response is not None:
        est_state[3:5] = [jnp.asarray(free_response[0], dtype), jnp.asarray(free_response[1], dtype)]
    ref_state = []
    if spec.reference:
        ref_state = list(_reference(consts, dt).init(dtype))
        if free_response is not None:
            ref_state = [jnp.asarray(free_response[i % 2], dtype) for i in range(len(ref_state))]
    a0 = _amplitude_of(spec, est_state, consts.b0, jnp.asarray(sigma0, dtype))
    head = [*_controller(spec, consts).init(a0, dtype), jnp.zeros((), dtype)]
    piezo = [consts.b0, jnp.zeros((), dtype)] if spec.piezo else []
    fb = [consts.b0] if spec.feedforward else []
    return jnp.stack([jnp.asarray(x, dtype) for x in head + piezo + fb + est_state + ref_state])


def _amplitude_of(spec: LoopSpec, est_state, b, sigma):
    if spec.estimator == "ideal":
        return b - sigma
    if spec.estimator == "peak":
        return est_state[2]
    if spec.estimator == "sync":
        return 2.0 * jnp.hypot(est_state[3], est_state[4])
    return 2.0 * jnp.hypot(est_state[-2], est_state[-1])


def loop_amplitude(spec: LoopSpec, ctrl, sigma):
    """The estimated amplitude held in a loop state vector ``ctrl`` (the slots `loop_size` describes)."""
    start, stop = _est_start(spec), _reference_start(spec)
    return _amplitude_of(spec, [ctrl[i] for i in range(start, stop)], ctrl[0], sigma)


def measured_amplitude(spec: LoopSpec, ctrl, sigma):
    """The amplitude the window's error sums are taken from: the reference lock-in's where
    `LoopSpec.reference`, else the loop's own estimate (`loop_amplitude`)."""
    if not spec.reference:
        return loop_amplitude(spec, ctrl, sigma)
    start = _reference_start(spec)
    return 2.0 * jnp.hypot(ctrl[start + 2 * REFERENCE_ORDER - 2], ctrl[start + 2 * REFERENCE_ORDER - 1])


def _gains_of(consts: LoopConsts, lost):
    """The hybrid's gain set in use: the second one while the probe is lost."""
    return Gains(*(jnp.where(lost > 0, g2, g1) for g1, g2 in zip(consts.gains, consts.gains_lost, strict=True)))


def loop_step(spec: LoopSpec, consts: LoopConsts, ctrl, n, z_tip, sigma, cos0, sin0, dt, feedforward=None):
    """Advance the loop state ``ctrl`` (a list of `loop_size` scalars: the step is written on
    scalars so that it fuses into one kernel) with the deflection at t_n (sample index ``n``); returns the new
    list (its first slot is the base for the next step). ``feedforward``: the profile's value this
    step adds to the command [nm] (`feedforward_at`, computed for many steps at once outside the
    step loop; None: read here)."""
    b = ctrl[0]
    start = _est_start(spec)
    est = _estimator(spec, consts, dt)
    inputs = EstimatorInputs(z_tip, b, sigma, cos0, sin0)
    est_state, (amplitude, _) = est.update(tuple(ctrl[start : _reference_start(spec)]), inputs)
    ref_state = []
    if spec.reference:
        ref_state, _ = _reference(consts, dt).update(tuple(ctrl[_reference_start(spec) :]), inputs)
    pid_state = PIDState(*ctrl[:STATE])
    if spec.feedforward:  # the controller's held output is its own slot, the base adds the profile
        pid_state = pid_state._replace(b=ctrl[feedback_slot(spec)])
    elif spec.piezo:  # the controller's held output is the piezo command, not the base itself
        pid_state = pid_state._replace(b=ctrl[_HEAD])
    lost = ctrl[STATE]
    gains = consts.gains
    controller = _controller(spec, consts)
    tick = (n % spec.every) == 0 if spec.every > 1 else True
    if spec.form == "hybrid":
        gap = consts.free_amplitude - consts.setpoint
        lose, regain = consts.setpoint + consts.loss_ratio * gap, consts.setpoint + 0.5 * consts.loss_ratio * gap
        was_lost = lost
        lost = jnp.where(lost > 0, amplitude > regain, amplitude > lose).astype(b.dtype)
        lost = jnp.where(tick, lost, was_lost)  # the state machine runs at the controller's samples
        gains = _gains_of(consts, lost)
        # bumpless switch: Kp and Kd change through the integral, not as a jump of the base
        moved = controller.transfer(pid_state, _gains_of(consts, was_lost), gains, amplitude, dt * spec.every)
        switched = lost != was_lost
        pid_state = PIDState(*(jnp.where(switched, a, o) for a, o in zip(moved, pid_state, strict=True)))
    new_pid, _ = controller.update(pid_state, gains, amplitude, dt * spec.every)
    if spec.every > 1:  # zero-order hold: the controller acts on every `every`-th step only
        new_pid = PIDState(*(jnp.where(tick, a, o) for a, o in zip(new_pid, pid_state, strict=True)))
    command = new_pid.b
    if spec.feedforward:
        u = feedforward_at(spec, consts, n, dt) if feedforward is None else feedforward
        command = jnp.clip(command + u, consts.b_min, consts.b_max)
    head = [command, *new_pid[1:], lost]
    if spec.piezo:
        b_new, rate = piezo_step(b, ctrl[_HEAD + 1], command, consts.piezo_omega, consts.piezo_damping, dt)
        head = [b_new, *head[1:], command, rate]
    if spec.feedforward:
        head = head + [new_pid.b]
    return head + list(est_state) + list(ref_state)


def feedforward_at(spec: LoopSpec, consts: LoopConsts, n, dt):
    """The feedforward profile's value [nm] that step ``n`` (a step index, or an array of them)
    adds to the base command: the profile at t_{k+1}, when the command written at the
    controller's latest sample k takes effect (the DAC is written at the controller's samples, so
    with ``every`` > 1 the profile is held with the controller's output, not stepped finer than
    the DAC can)."""
    k = n - n % spec.every if spec.every > 1 else n
    return _profile_at(consts, (k + 1).astype(dt.dtype) * dt)


def _profile_at(consts: LoopConsts, t):
    """The feedforward profile at time ``t`` [us]: linear between samples, constant beyond."""
    values = consts.ff_values
    m = values.shape[0]
    s = jnp.clip((t - consts.ff_start) / consts.ff_spacing, 0.0, m - 1.0)
    i = jnp.clip(jnp.floor(s).astype(jnp.int32), 0, m - 2)
    f = s - i.astype(s.dtype)
    return values[i] * (1.0 - f) + values[i + 1] * f
