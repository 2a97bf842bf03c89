"""A tuning problem: a cantilever, a loop and calibration surfaces, each run from the engaged state.

`make_problem` validates the choices; `prepare` engages the loop once over a flat at 0 (the
cantilever oscillating at the set-point, `afmjax.engage`), moves that state onto each surface's
starting height and stacks the surfaces, so that an objective runs every surface at once under
`vmap` and measures tracking, not start-up.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import afmjax as aj
from afmjax.loop import Control, LoopSpec, make_control

from .calibration import calibration_surfaces, is_block, parse_spec, surface_label
from .family import check_family, draw_surfaces, family_dict

__all__ = [
    "Problem",
    "Prepared",
    "make_problem",
    "prepare",
    "replicate",
    "REPLICA_DZ_NM",
    "REPLICA_NOISE",
    "DETECTOR_NOISE",
    "engaged_initial",
    "start_heights",
    "instrument",
    "contact_law",
    "surface_labels",
    "problem_dict",
    "q_floor_of",
    "held_out_problem",
    "envelope_problem",
    "ENVELOPE",
    "line_of",
    "line_shift_of",
    "LINE_SHIFT",
    "JUDGED_FROM",
    "is_block",
    "OBJECTIVES",
    "first_line",
]

NM = 1e-9


@dataclasses.dataclass(frozen=True)
class Problem:
    """What a loop is tuned for: the instrument, the loop's form and the calibration scans.

    ``preset``: the parameter set (`afmjax.PRESETS`) whose contact law (and, without
    ``params``, whose parameters) the problem uses; ``params``: the instrument's own
    `afmjax.Params` (SI; None: the preset's); ``impact``: 'reset' or 'none' (None: the
    preset's); ``surfaces``: calibration surface specs (`tuning.calibration`: ``square``,
    ``square:HEIGHT_NM,PITCH_UM``, ``profile:FILE.csv``, ...) or `afmjax.Surface` profiles;
    controller ``form`` and ``estimator``; ``setpoint`` A_r / A_f; ``lockin_bandwidth`` [Hz];
    ``dt`` [s]; ``periods`` of each tracking run and ``warm_periods`` of the engaging run (in
    periods of the lowest drive tone); ``scan_speed`` [m/s]; ``line_length`` [m] of the line the
    surfaces are laid over (None: what the scan covers in ``periods``); ``q_effective``:
    Q-control at that effective Q_1 with the free amplitude kept (`afmjax.q_controlled`; None:
    off); ``drive_limit``: the most Q-control may raise the dither drive, as a factor on the drive
    without it (`afmjax.DRIVE_LIMIT`; it sets the lowest Q_eff, `afmjax.q_floor`; None: no
    limit); ``reference``: take the error sums from a fixed reference lock-in
    (`afmjax.loop.REFERENCE_BANDWIDTH`, the default loop's own) instead of the loop's own
    estimate, so that loops with other detectors (a tuned lock-in bandwidth, ``sync``) are
    measured alike (a loop can otherwise lower its measured error by smoothing its estimate);
    ``lines``: scan each surface as that many lines in order, trace then retrace, the loop's
    state carried on (`afmjax.raster`), judged on the lines after the first (1: one trace from
    the engaged state); the loop then carries line-to-line feedforward (`afmjax.feedforward`,
    its settings 0 unless tuned); ``line_shift``: how far the features move along the line from
    one line to the next [m] (a drifting or rotated sample, so that a learned profile must
    generalise, not replay; None: `LINE_SHIFT` of the line), the retrace's the other way;
    ``envelope``: (speed factor, height factor) >= 1: the tuners also select on the problem's
    surfaces scanned that much faster with every feature that much higher (`envelope_problem`),
    so that the loop they pick holds over the range a user scans in, not at one point (None:
    the problem alone); ``specimen``: the problem is a measured image's row blocks
    (`tuning.specimen`): ``surfaces`` are blocks of ``lines`` consecutive scan lines (each
    `afmjax.Surface` leaf with a leading line axis, every line its own row), and the held-out
    conditions are the specimen's other blocks (None: calibration lines); ``objective``: what
    the tuners minimise per surface, 'ise' (the amplitude error's ISE [nm^2 s]) or 'topography'
    (the squared topography RMSE [nm^2], what the image shows: on tall features the tip leaves
    the sample, where the amplitude error is capped at A_f - A_r whatever the loop does);
    ``family``: a `tuning.family.Family`: every replicated run (`replicate`) scans its own draw
    of the calibration shapes (heights, pitch, edges, drift between lines, speed), keyed by its
    stream, so that the tuners select on a sample of specimens rather than on three lines (None:
    the shapes as given; an ``envelope``'s corner keeps them as given); ``adapt``: the loop can
    retune its gains from line to line (`afmjax.adaptation`; off unless a method sets it)."""

    preset: str = "tapping"
    surfaces: tuple = ("flat", "ramp", "square")
    form: str = "pi"
    estimator: str = "lockin"
    setpoint: float = 0.9
    lockin_bandwidth: float = 20e3
    dt: float = 8e-9
    periods: float = 300.0
    warm_periods: float = 800.0
    scan_speed: float = 1e-6 / 1e-3
    smooth_contact_time: float | None = 200e-9
    smooth_restitution: float | None = 0.3
    q_effective: float | None = None
    reference: bool = True
    params: aj.Params | None = None
    impact: str | None = None
    line_length: float | None = None
    drive_limit: float | None = aj.DRIVE_LIMIT
    lines: int = 1
    line_shift: float | None = None
    envelope: tuple | None = None
    specimen: object = None
    objective: str = "ise"
    family: object = None
    adapt: bool = False


OBJECTIVES = ("ise", "topography")


def first_line(surface):
    """A block's first line (`is_block`), or ``surface`` itself."""
    return jax.tree.map(lambda a: np.asarray(a)[0], surface) if is_block(surface) else surface


# of the line per line: 5 nm on a 1 um line, as a grating rotated 17 deg off the slow axis at 64
# lines per um, or a drift of 2.5 um/s at 2 ms per line pair, far more than a settled instrument's:
# a learned profile must follow edges that move, not replay the last line
LINE_SHIFT = 0.005
JUDGED_FROM = 1  # the first line judged (the first has nothing to learn from)


def line_shift_of(problem: Problem) -> float:
    """The features' move from one line to the next [m]: ``line_shift``, or `LINE_SHIFT` of the line."""
    return LINE_SHIFT * line_of(problem) if problem.line_shift is None else float(problem.line_shift)


def instrument(problem: Problem) -> aj.Params:
    """The problem's instrument: its own ``params``, or its preset's."""
    return aj.get_preset(problem.preset).params if problem.params is None else problem.params


# the grid's ranges on the tapping lever (Q 100 at 285 kHz: the amplitude's time constant 2Q/w
# is 112 us): Kp is a ratio of lengths and keeps its range on any lever; Ki [1/s] scales with
# 1/tau, so that a slower lever's integral gains are inside its grid (a soft 70 kHz lever of Q
# 200, tau 0.91 ms: ZN-PI's Ki 519 /s lay below the fixed 1e3 /s floor)
KP_RANGE = (0.1, 30.0)
KI_RANGE = (1e3, 1e6)


def amplitude_time_constant(params: aj.Params) -> float:
    """The amplitude's time constant of mode 1 [s]: 2 Q / w (how fast the amplitude can follow)."""
    return 2.0 * float(np.asarray(params.Q)[0]) / (2.0 * np.pi * float(np.asarray(params.f)[0]))


def gain_ranges(problem: Problem) -> tuple[tuple[float, float], tuple[float, float]]:
    """The grid's (Kp, Ki) ranges for ``problem``'s lever: `KP_RANGE`, and `KI_RANGE` scaled by
    the tapping lever's amplitude time constant over this one's (`amplitude_time_constant`;
    the tapping lever's own ranges exactly)."""
    scale = amplitude_time_constant(aj.get_preset("tapping").params) / amplitude_time_constant(instrument(problem))
    return KP_RANGE, (KI_RANGE[0] * scale, KI_RANGE[1] * scale)


def contact_law(problem: Problem) -> str:
    """The problem's impact law: its own ``impact``, or its preset's."""
    return aj.get_preset(problem.preset).impact if problem.impact is None else problem.impact


def surface_labels(problem: Problem) -> tuple:
    """The names the problem's surfaces go by in tables and JSON (`tuning.calibration.surface_label`)."""
    if problem.specimen is not None:
        return tuple(problem.specimen.labels)
    return tuple(surface_label(s, i) for i, s in enumerate(problem.surfaces))


def problem_dict(problem: Problem) -> dict:
    """The problem as plain values (JSON): every field, the instrument's parameters in full
    (`afmjax.params_to_dict`), the surfaces by label."""
    out = {f.name: getattr(problem, f.name) for f in dataclasses.fields(problem)}
    out["params"] = aj.params_to_dict(instrument(problem))
    out["impact"] = contact_law(problem)
    out["surfaces"] = list(surface_labels(problem))
    if problem.specimen is not None:
        out["specimen"] = problem.specimen.record()
    out["family"] = family_dict(problem.family)
    return out


def q_floor_of(problem: Problem) -> float:
    """The lowest Q_eff the problem's instrument reaches under its drive limit (0: no limit)."""
    if problem.drive_limit is None:
        return 0.0
    return aj.q_floor(instrument(problem), problem.drive_limit)


def line_of(problem: Problem) -> float:
    """The line [m] the problem's surfaces are laid over: its ``line_length``, or what the scan
    covers in its ``periods``."""
    if problem.line_length is not None:
        return problem.line_length
    return problem.scan_speed * problem.periods / float(np.min(instrument(problem).drive_frequency))


def held_out_problem(problem: Problem) -> Problem:
    """Conditions no method selects on: the same line scanned at twice the speed (in half the
    periods), every square wave replaced by one 1.6x as high at 0.7x the pitch (a problem without
    one gets an 8 nm square wave of pitch 0.35 line), judged on fresh noise streams by the caller.
    A measured specimen's problem holds out its other row blocks instead, at the same speed
    (`tuning.specimen.Specimen`)."""
    if problem.specimen is not None:
        return dataclasses.replace(
            problem, surfaces=problem.specimen.held_out, specimen=problem.specimen.judged_held_out(), envelope=None
        )
    line = line_of(problem)
    surfaces = []
    for spec in problem.surfaces:
        if isinstance(spec, str) and parse_spec(spec)[0] == "square":
            args = parse_spec(spec)[1]
            h, p = args if args else (5.0, line / 2 / 1e-6)
            spec = f"square:{1.6 * h:.6g},{0.7 * p:.6g}"
        surfaces.append(spec)
    if not any(isinstance(s, str) and s.startswith("square") for s in surfaces):
        surfaces.append(f"square:8,{0.35 * line / 1e-6:.6g}")
    return dataclasses.replace(
        problem,
        scan_speed=2 * problem.scan_speed,
        periods=problem.periods / 2,
        line_length=line,
        surfaces=tuple(surfaces),
        envelope=None,
        family=None,
    )


# the default envelope over lines: a scan half again as fast over features a third higher, as a
# user speeds up or meets a taller grating without retuning (an assumption stated, not a
# measurement). A learned feedforward is what makes a loop specific to one speed; the held-out
# conditions (2x the speed, 1.6x the height at 0.7x the pitch) lie beyond it on every axis.
ENVELOPE = (1.5, 1.3)


def envelope_problem(problem: Problem) -> Problem:
    """The envelope's corner of ``problem``: the same line scanned ``envelope[0]`` x faster (in
    that much fewer periods) over its surfaces with every feature ``envelope[1]`` x as high (as
    profiles, whatever their shape), the line shift kept; no envelope of its own."""
    speed, height = problem.envelope
    line = line_of(problem)
    fast = speed * problem.scan_speed

    # features scaled about each profile's first height (0 for every calibration shape), so
    # that a user's profile on an offset keeps its offset
    def scaled(s):
        first = np.ravel(s.table_h)[0]  # of a block of lines: its first line's
        return dataclasses.replace(s, table_h=first + height * (np.asarray(s.table_h) - first))

    profiles = tuple(scaled(s) for s in calibration_surfaces(problem.surfaces, line, fast))
    return dataclasses.replace(
        problem,
        scan_speed=fast,
        periods=problem.periods / speed,
        line_length=line,
        line_shift=line_shift_of(problem),
        surfaces=profiles,
        envelope=None,
        family=None,
    )


def make_problem(**kw) -> Problem:
    """A validated `Problem` (`afmjax.ParameterError` names a bad field)."""
    if "surfaces" in kw and not isinstance(kw["surfaces"], tuple):
        kw["surfaces"] = tuple(kw["surfaces"])
    if isinstance(kw.get("envelope"), list):
        kw["envelope"] = tuple(kw["envelope"])
    problem = Problem(**kw)
    aj.get_preset(problem.preset)
    if problem.params is not None:
        if not isinstance(problem.params, aj.Params):
            raise aj.ParameterError("params", type(problem.params).__name__, "afmjax.Params (or None: the preset's)")
        aj.validate_params(problem.params)
    if problem.impact is not None and problem.impact not in aj.run.IMPACTS:
        raise aj.ParameterError("impact", problem.impact, f"one of {', '.join(aj.run.IMPACTS)} (or None: the preset's)")
    if not problem.surfaces:
        raise aj.ParameterError("surfaces", "", "at least one surface")
    if problem.objective not in OBJECTIVES:
        raise aj.ParameterError("objective", problem.objective, f"one of {', '.join(OBJECTIVES)}")
    for s in problem.surfaces:
        if not isinstance(s, aj.Surface):
            parse_spec(s)
        elif s.kind != "profile":
            raise aj.ParameterError("surfaces", s.kind, "profile surfaces (afmjax.profile), which stack under vmap")
    blocks = [is_block(s) for s in problem.surfaces]
    if any(blocks):
        shapes = {np.shape(s.table_h) for s in problem.surfaces if is_block(s)}
        if not all(blocks) or len(shapes) > 1 or np.shape(problem.surfaces[0].p)[0] != problem.lines:
            raise aj.ParameterError(
                "surfaces",
                f"blocks of {sorted(shapes)} lines x points",
                f"blocks of {problem.lines} lines (lines), every one of one table size, not mixed with single profiles",
            )
    if problem.specimen is not None and len(problem.specimen.labels) != len(problem.surfaces):
        labels = len(problem.specimen.labels)
        raise aj.ParameterError("specimen", labels, f"a label per surface ({len(problem.surfaces)})")
    if problem.line_length is not None and not (np.isfinite(problem.line_length) and problem.line_length > 0):
        raise aj.ParameterError("line_length", problem.line_length, "a scan line > 0 m (or None: the scan's length)")
    make_control(
        problem.form,
        setpoint=problem.setpoint,
        estimator=problem.estimator,
        lockin_bandwidth=problem.lockin_bandwidth,
        reference=problem.reference,
    )
    if problem.q_effective is not None and not (np.isfinite(problem.q_effective) and problem.q_effective > 0):
        raise aj.ParameterError("q_effective", problem.q_effective, "an effective quality factor > 0 (or None: off)")
    if problem.drive_limit is not None:
        floor = aj.q_floor(instrument(problem), problem.drive_limit)  # checks the limit too
        if problem.q_effective is not None and problem.q_effective < floor * (1 - 1e-9):
            raise aj.ParameterError(
                "q_effective",
                problem.q_effective,
                f">= {floor:.4g}: lower needs the drive raised over {problem.drive_limit:g}x (drive_limit)",
            )
    if not (isinstance(problem.lines, int) and 1 <= problem.lines <= 64):
        raise aj.ParameterError("lines", problem.lines, "a whole number of scan lines from 1 to 64")
    if problem.line_shift is not None and not (np.isfinite(problem.line_shift) and problem.line_shift >= 0):
        raise aj.ParameterError("line_shift", problem.line_shift, "a shift >= 0 m per line (None: 0.5 % of the line)")
    if problem.envelope is not None:
        env = problem.envelope
        numbers = isinstance(env, tuple) and len(env) == 2 and all(isinstance(v, (int, float)) for v in env)
        if not (numbers and all(np.isfinite(v) and v >= 1 for v in env)):
            raise aj.ParameterError("envelope", env, "(speed factor, height factor), each >= 1 (or None: off)")
    if problem.family is not None:
        check_family(problem.family)
        if problem.specimen is not None:
            raise aj.ParameterError("family", "with a specimen", "calibration shapes (a specimen holds out its rows)")
        for s in problem.surfaces:
            if not isinstance(s, str) or parse_spec(s)[0] == "profile":
                raise aj.ParameterError("family", surface_label(s, 0), "calibration shapes by name (flat, ramp, ...)")
    for name in ("dt", "periods", "warm_periods", "scan_speed"):
        value = getattr(problem, name)
        if not (np.isfinite(value) and value > 0):
            raise aj.ParameterError(name, value, "a finite value > 0")
    return problem


class Prepared(NamedTuple):
    problem: Problem
    params: aj.Params
    run: aj.Run
    spec: LoopSpec
    control: Control  # the template: gains are replaced per evaluation
    surfaces: aj.Surface  # stacked, leading axis = surface
    initial: jnp.ndarray  # (surfaces x replicas, state) engaged states
    mode: str
    replicas: int = 1  # runs per surface, the engaged state perturbed by REPLICA_DZ_NM each
    replica_offset: int = 0  # the first replica's perturbation, in REPLICA_DZ_NM (or its stream)
    noise: str = "offset"  # what makes replicas differ: `REPLICA_NOISE`
    keys: np.ndarray | None = None  # (surfaces x replicas, 2) raw uint32 keys of the thermal streams
    plain: aj.Params | None = None  # ``params`` before Q-control (what a tuned Q_eff is applied to)
    # the sample budget tuners keep to: `tuning.objective.Budget`, or a number [aJ per period] (`combine`)
    budget: object = None
    # the envelope's corner (`envelope_problem`), prepared alike and replicated with these runs:
    # what the tuners select on besides (`tuning.objective.objective`); None: no envelope
    envelope: object = None
    # the manual loop's objective on these runs' part (the problem, or the corner), by which an
    # envelope's mean divides each part (`tuning.objective.over_envelope`); 1: as they are
    scale: float = 1.0


def tracking_run(problem: Problem, params: aj.Params, spec: LoopSpec, *, mode: str = "exact") -> aj.Run:
    """The run every surface of ``problem`` is tracked with (observed as the tuner reads it).

    Exact-mode runs are laid out for vmap (`afmjax.make_run`'s ``batched``); the smooth ones,
    which reverse mode differentiates, keep the packed state: the scan's transpose with one
    carry per slot is a much larger program (its compilation crashed once in a full test run)."""
    return aj.make_run(
        params,
        dt=problem.dt,
        periods=problem.periods,
        window=problem.periods,
        mode=mode,
        impact=contact_law(problem),
        loop=spec,
        records=200,
        observe="loop",
        batched=mode == "exact",
    )


def prepare(problem: Problem, *, mode: str = "exact") -> Prepared:
    """Engage once and build the stacked tracking runs (``mode`` 'exact' or 'smooth')."""
    params = instrument(problem)
    if mode == "smooth":
        from afmjax.contact import MIN_CONTACT_STEPS

        contact = problem.smooth_contact_time or MIN_CONTACT_STEPS * problem.dt
        params = aj.replace(params, contact_time=contact)
        if problem.smooth_restitution is not None:
            params = aj.replace(params, restitution=problem.smooth_restitution)
    plain = params
    free = 0.0
    if problem.q_effective is not None:  # the drive raised so that A_f, and so A_r, stay the problem's
        params = aj.q_controlled(plain, float(problem.q_effective), drive_limit=problem.drive_limit)
        free = float(np.asarray(plain.drive_amplitude)[0])
    control, spec = make_control(
        problem.form,
        setpoint=problem.setpoint,
        estimator=problem.estimator,
        lockin_bandwidth=problem.lockin_bandwidth,
        free_amplitude=free,
        reference=problem.reference,
        feedforward=problem.lines > 1,
        adapt=problem.adapt,
        ff_gain=0.0,
        ff_lead=0.0,
        ff_bandwidth=0.0,
    )
    f_low = float(np.min(params.drive_frequency))
    duration = problem.periods / f_low
    length = problem.scan_speed * duration if problem.line_length is None else problem.line_length
    surfaces = calibration_surfaces(problem.surfaces, length, problem.scan_speed)
    run = tracking_run(problem, params, spec, mode=mode)
    # engaged once over a flat with a gentle integral gain (it just has to settle, and it leaves
    # the loop's state, estimator included, in the layout the tuned runs continue), then moved
    # onto each surface's starting height
    heights = _heights(surfaces)
    run_in = _engaging_run(problem, plain, spec, mode, batched=mode == "exact" and problem.q_effective is not None)
    initial = aj.engage(params, control, spec, dt=problem.dt, height=heights, run=run_in)
    stacked = aj.surfaces.stack(surfaces)
    corner = None if problem.envelope is None else prepare(envelope_problem(problem), mode=mode)
    return Prepared(problem, params, run, spec, control, stacked, initial, mode, plain=plain, envelope=corner)


REPLICA_DZ_NM = 1e-3
REPLICA_NOISE = ("instrument", "thermal", "offset")
REPLICA_TEMPERATURE = 300.0  # K
# the optical lever's white deflection noise of 'instrument' replicas [m/sqrt(Hz)]: a low-noise
# optical-lever sensor reaches 17 fm/sqrt(Hz) (Fukuma et al., Rev. Sci. Instrum. 76, 053704,
# 2005); 100 fm/sqrt(Hz) is taken here for a commercial head, several times that, as a stated
# assumption rather than a measurement
DETECTOR_NOISE = 100e-15


def replicate(
    prep: Prepared,
    replicas: int,
    *,
    offset: int = 0,
    noise: str | None = None,
    temperature: float = REPLICA_TEMPERATURE,
    detector_noise: float = DETECTOR_NOISE,
    seed: int = 0,
) -> Prepared:
    """``prep`` with every surface run ``replicas`` times. ``noise`` (default: ``prep``'s) says
    how replicas differ: 'instrument', the instrument's own noise: the thermal force at
    ``temperature`` [K] and the detector's white noise of density ``detector_noise``
    [m/sqrt(Hz)] on the deflection that the loop and Q-control read, with replica k's own
    streams (key ``offset`` + k of surface s under ``seed``); 'thermal', the thermal force alone;
    'offset', no noise, replica k's engaged deflection moved by (``offset`` + k) x `REPLICA_DZ_NM`.
    At aggressive gains the impacting loop amplifies either into a different error history
    (measured: an ISE spread of 20-50 % for 1e-4 changes of Kp), so metrics are the replicas'
    mean, an estimate of the expected error, with a spread to quote. A different ``offset`` gives
    runs disjoint from these (tuners select on one set, the comparison judges on another); every
    gain set sees the same replicas (common random numbers)."""
    noise = prep.noise if noise is None else noise
    if not (isinstance(replicas, int) and replicas >= 1):
        raise aj.ParameterError("replicas", replicas, "a whole number >= 1")
    if not (isinstance(offset, int) and offset >= 0):
        raise aj.ParameterError("offset", offset, "a whole number >= 0")
    if noise not in REPLICA_NOISE:
        raise aj.ParameterError("replica noise", noise, f"one of {', '.join(REPLICA_NOISE)}")
    if noise != "offset" and not (np.isfinite(temperature) and temperature > 0):
        raise aj.ParameterError("temperature", temperature, f"a temperature > 0 K for {noise} replicas")
    if not (np.isfinite(detector_noise) and detector_noise >= 0):
        raise aj.ParameterError("detector_noise", detector_noise, "a density >= 0 m/sqrt(Hz)")
    density = detector_noise if noise == "instrument" else 0.0
    base = prep.initial.reshape(-1, prep.replicas, prep.initial.shape[-1])[:, 0]
    if prep.noise == "offset":
        base = base.at[:, 0].add(-prep.replica_offset * REPLICA_DZ_NM)  # back to the engaged state
    n_surfaces = base.shape[0]
    initial = _replicated(base, replicas, offset, noise)
    if noise == "offset":
        temperature, keys, sources = 0.0, None, ()
    else:
        sources = ("thermal", "detector") if density > 0 else ("thermal",)
        root = jax.random.key(seed)
        keys = np.stack(
            [
                np.asarray(jax.random.key_data(jax.random.fold_in(jax.random.fold_in(root, s), offset + k)))
                for s in range(n_surfaces)
                for k in range(replicas)
            ]
        )
    # the instrument before Q-control too: a tuned Q_eff is applied to it (`tuning.objective.configure`)
    noisy = dict(temperature=float(temperature), detector_noise=float(density))
    params = aj.replace(prep.params, **noisy)
    plain = None if prep.plain is None else aj.replace(prep.plain, **noisy)
    if prep.problem.family is not None:  # every run its own specimen, drawn on its stream
        line = line_of(prep.problem)
        drawn = draw_surfaces(
            prep.problem, line, prep.problem.scan_speed, seed=seed, streams=offset + np.arange(replicas)
        )
        surfaces = aj.surfaces.stack([s for row in drawn for s in row])
    else:
        single = jax.tree.map(
            lambda a: np.asarray(a).reshape(n_surfaces, prep.replicas, *np.shape(a)[1:])[:, 0], prep.surfaces
        )
        surfaces = jax.tree.map(lambda a: np.repeat(a, replicas, axis=0), single)
    run = dataclasses.replace(prep.run, noise=sources)
    kw = dict(offset=offset, noise=noise, temperature=temperature, detector_noise=detector_noise, seed=seed)
    corner = None if prep.envelope is None else replicate(prep.envelope, replicas, **kw)
    return prep._replace(
        envelope=corner,
        surfaces=surfaces,
        initial=initial,
        replicas=replicas,
        replica_offset=offset,
        noise=noise,
        keys=keys,
        params=params,
        run=run,
        plain=plain,
    )


def _replicated(base, replicas: int, offset: int, noise: str):
    """(surfaces x replicas, state) from one engaged state per surface: replica k's deflection
    moved by (``offset`` + k) x `REPLICA_DZ_NM` ('offset'), or the same state for every replica
    ('thermal': the replicas' streams differ instead)."""
    initial = jnp.repeat(base[:, None, :], replicas, axis=1)
    if noise == "offset":
        k = (offset + jnp.arange(replicas, dtype=base.dtype)) * REPLICA_DZ_NM
        initial = initial.at[:, :, 0].add(k[None, :])
    return initial.reshape(-1, base.shape[-1])


def evaluation_steps(prep: Prepared, replicas: int | None = None) -> int:
    """Trajectory-steps of one evaluation on ``prep``, its envelope's corner included: every
    surface's ``replicas`` runs (default ``prep``'s), each line of a problem over lines scanned
    twice (trace, retrace; ``prep.run`` is one scan)."""
    steps = 0
    while prep is not None:
        scans = 2 * prep.problem.lines if prep.problem.lines > 1 else 1
        steps += len(prep.problem.surfaces) * (replicas or prep.replicas) * prep.run.n_steps * scans
        prep = prep.envelope
    return steps


def start_heights(prep: Prepared) -> list:
    """The sample height [m] under the tip at the start of each of ``prep``'s surfaces."""
    first = jax.tree.map(lambda a: np.asarray(a)[:: prep.replicas], prep.surfaces)
    return _heights([jax.tree.map(lambda a, i=i: a[i], first) for i in range(len(prep.problem.surfaces))])


def _heights(surfaces) -> list:
    """The sample height [m] under the tip at the start of each of ``surfaces``."""
    with jax.ensure_compile_time_eval():  # the profiles are constants, also inside a traced objective
        return [aj.start_height(first_line(s)) for s in surfaces]


def _engaging_run(problem: Problem, plain: aj.Params, spec: LoopSpec, mode: str, *, batched: bool) -> aj.Run:
    """The engaging run of `prepare` and `engaged_initial`, noiseless (a run compiled without the
    thermal force ignores it). A Q-controlled instrument (exact mode) engages with the batched
    layout, the one that `engaged_initial` vmaps over candidates inside an objective (several
    times faster for a batch of candidates), so that a tuned Q_eff is judged from the very
    state it was selected from. The instrument without Q-control keeps the packed run: its
    states differ from the batched run's by float32 rounding that 800 impacting periods amplify
    to ~3e-4 nm, and the automated ZN search reads a single run from that state (its Ku moved
    from 31 to 55 on that change; experiments/zn_sensitivity.py measures how much it moves)."""
    return aj.engaging_run(
        aj.replace(plain, temperature=0.0, detector_noise=0.0),
        spec,
        dt=problem.dt,
        periods=problem.warm_periods,
        mode=mode,
        impact=contact_law(problem),
        batched=batched,
    )


def engaged_initial(prep: Prepared, params: aj.Params, control):
    """``prep``'s initial states as `prepare` and `replicate` would have built them for the
    instrument ``params`` (traced values welcome: a tuned Q_eff, say): engaged over a flat with
    ``control``'s detector and set-point (the gentle engaging gains, `afmjax.engage`), moved onto
    each surface's start and replicated. A candidate instrument is so selected from the state it
    will be judged from (selecting from the state engaged without Q-control picked, at 4x CMA's
    budget, a loop that looked 450x better on the selecting runs than from its own engaged
    state). The engaged state is a start, not a tuned quantity: gradients stop at it."""
    concrete = prep.plain if prep.plain is not None else prep.params
    run = _engaging_run(prep.problem, concrete, prep.spec, prep.mode, batched=prep.mode == "exact")
    quiet = aj.replace(params, temperature=0.0, detector_noise=0.0)
    base = aj.engage(quiet, control, prep.spec, height=start_heights(prep), dt=prep.problem.dt, run=run)
    return _replicated(jax.lax.stop_gradient(base), prep.replicas, prep.replica_offset, prep.noise)
