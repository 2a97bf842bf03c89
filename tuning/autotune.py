"""The gradient autotuner: Adam on log-gains through the smooth-mode scan, judged in exact mode.

Gains are parameterised as log values (positive, scale-free steps). Each iteration takes
`jax.value_and_grad` of the smooth-mode robust objective (reverse mode through the checkpointed
scan: memory grows with the number of chunks, not of steps), clips the gradient's global norm,
and undoes any step that raised the smooth objective (its forward value is exact even when the
gradient is truncated) or made it non-finite, halving the step size and resetting Adam's
moments. Every ``eval_every`` iterations the current gains are evaluated on the exact
hybrid model, and the best exact-mode gains seen are kept; the tuner stops after ``steps``
iterations or when ``patience`` exact evaluations in a row brought no improvement. With the
smoothing gradient every iteration is an exact evaluation, and ``stall`` iterations in a row
without a new best end a chain.
"""

from __future__ import annotations

import inspect
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

import afmjax as aj

from .objective import log_bounds, objective
from .problem import Prepared, evaluation_steps

__all__ = [
    "TuneResult",
    "autotune",
    "raced",
    "value_and_gradient",
    "smoothed_gradient",
    "smoothed_gradients",
    "GRADIENTS",
    "time_rounds",
]

GRADIENTS = ("reverse", "forward", "smoothing")
# the share of the steps that `raced`'s chains race before the best goes on alone: two chains of 16
# steps each run to the end judged at a median 0.457x ZN-PI over five seeds of the default tune, a
# race of 8 then 16 at 0.302x over three (`experiments/tune_seeds.py`)
RACE_FRACTION = 1 / 3
SMOOTHING_DIRECTIONS = 4  # antithetic pairs: 9 evaluations per iteration, one vmapped call


def value_and_gradient(f, mode: str = "forward"):
    """``x -> (f(x), df/dx)`` for a scalar ``f`` of a small vector ``x``: 'reverse' is
    `jax.value_and_grad`; 'forward' pushes one tangent per entry of ``x`` through `jax.jvp`,
    vmapped into one pass (its cost grows with len(x), not with the run's memory)."""
    if mode == "reverse":
        return jax.value_and_grad(f)
    if mode != "forward":
        raise aj.ParameterError("gradient", mode, "reverse or forward (smoothing: `smoothed_gradient`)")

    def both(x):
        values, derivs = jax.vmap(lambda t: jax.jvp(f, (x,), (t,)))(jnp.eye(x.shape[0], dtype=x.dtype))
        return values[0], derivs

    return both


def smoothed_gradient(f, *, directions: int, sigma: float):
    """``(x, key) -> (f(x), g)``: antithetic Gaussian smoothing of a scalar ``f`` of a small
    vector, g = mean_k u_k (f(x + s u_k) - f(x - s u_k)) / (2 s) over ``directions`` normal
    directions u_k drawn from ``key``, s = ``sigma``. The gradient of f smoothed by a Gaussian of
    width s: it needs values only, so ``f`` may be the exact (impacting) objective itself; all
    2 K + 1 evaluations are one vmapped call, split over the devices (`afmjax.devices`)."""
    many = smoothed_gradients(f, directions=directions, sigma=sigma)

    def both(x, key):
        values, grads = many(x[None], jax.random.key_data(key)[None])
        return values[0], grads[0]

    return both


def smoothed_gradients(f, *, directions: int, sigma: float):
    """`smoothed_gradient` for several points at once: ``(X, key_data) -> (values, G)``, X (C, n)
    points, ``key_data`` (C, ...) raw keys (`jax.random.key_data`), every point's 2 K + 1
    probes in one call split over the devices; row c is `smoothed_gradient` at X[c] with
    that key."""

    def both(x, keys):
        keys = jax.random.wrap_key_data(keys)
        u = jax.vmap(lambda k: jax.random.normal(k, (directions, x.shape[1]), x.dtype))(keys)
        probes = jnp.concatenate([x[:, None], x[:, None] + sigma * u, x[:, None] - sigma * u], axis=1)
        values = aj.devices.spread_vmap(f)(probes.reshape(-1, x.shape[1])).reshape(x.shape[0], -1)
        diff = (values[:, 1 : 1 + directions] - values[:, 1 + directions :]) / (2.0 * sigma)
        return values[:, 0], jnp.mean(diff[:, :, None] * u, axis=1)

    return both


class TuneResult(NamedTuple):
    """``gains`` {name: SI value} (best in exact mode); ``objective`` its exact robust objective;
    ``history`` one dict per iteration (smooth objective, exact objective where evaluated, gains);
    ``evaluations`` (smooth gradients, exact runs); ``wall_s``; ``chains``: from `raced`, the
    best objective each raced chain reached (empty for one chain); ``points``: per chain, every
    point it evaluated exactly, as (objective, gains) pairs (`tuning.finalist.final_pick`'s
    candidates; a raced chain's continuation is its winner's)."""

    gains: dict
    objective: float
    history: list
    evaluations: dict
    wall_s: float
    chains: tuple = ()
    points: tuple = ()


def autotune(
    smooth: Prepared,
    exact: Prepared,
    start: dict,
    *,
    steps: int = 30,
    learning_rate: float = 0.15,
    clip: float = 1.0,
    eval_every: int = 3,
    patience: int = 4,
    stall: int | None = None,
    robust: str = "mean",
    weights=(0.0, 0.0, 0.0),
    truncate: float | None = 20.0,
    gradient: str = "reverse",
    directions: int = SMOOTHING_DIRECTIONS,
    sigma: float = 0.1,
    seed: int = 0,
    progress: bool = True,
    evaluators=None,
    deadline: float | None = None,
) -> TuneResult:
    """Tune the gains named in ``start`` ({name: positive SI value}) on ``smooth`` (the surrogate,
    `prepare(..., mode='smooth')`; None with the 'smoothing' gradient, which needs none), keeping
    the best in ``exact``. ``truncate``: backpropagate through segments of that many periods only
    (None: the whole run). Measured on the default
    problem at Kp = 9.8, Ki = 4e4: |dJ/dlog Kp| = 5e-5 (10 periods), 1.5e-3 (30), 850 (100),
    1e15 (300), 6e33 (600, float32 overflow beyond); at Kp = 3, Ki = 2e4 every horizon agrees.
    ``gradient``: `GRADIENTS` -- 'reverse' (`jax.value_and_grad` through the checkpointed scan, the
    default) or 'forward' (one jvp per tuned gain, batched: no reverse pass, ~2x faster); one
    derivative, evaluated in two orders whose float32 rounding an impacting orbit can amplify
    (`experiments/gradient_modes.py`); or 'smoothing' (`smoothed_gradient` of the exact objective
    on ``exact`` itself, ``directions`` antithetic pairs of width ``sigma`` in log units, drawn
    from ``seed``: no surrogate, and every iteration's value is an exact evaluation).
    ``evaluators``: the compiled (objective, value-and-gradient, batched value-and-gradient or
    None) of `_evaluators` for these settings, which `raced`'s chains share (built here when None).
    ``deadline``: a `time.perf_counter` time by which the iterations end: none starts that the
    last one's duration says would end after it (the best so far is kept; ``history`` is short).
    ``stall``: with the smoothing gradient, the chain ends after this many iterations in a row
    without a new best value on ``exact`` (None: it runs its ``steps``)."""
    if gradient not in GRADIENTS:
        raise aj.ParameterError("gradient", gradient, f"one of {', '.join(GRADIENTS)}")
    _check_directions(gradient, directions)
    if gradient == "smoothing" and not (np.isfinite(sigma) and sigma > 0):
        raise aj.ParameterError("sigma", sigma, "a smoothing width > 0 (log units)")
    if smooth is None and gradient != "smoothing":
        raise aj.ParameterError("smooth", smooth, f"a smooth-mode Prepared for the {gradient} gradient")
    _check_stall(stall)
    names = tuple(start)
    for name, value in start.items():
        if not (np.isfinite(value) and value > 0):
            raise aj.ParameterError(name, value, "a positive starting gain (the tuner works on log gains)")
    lower, upper = log_bounds(names)
    dtype = exact.initial.dtype
    lower, upper = jnp.asarray(lower, dtype), jnp.asarray(upper, dtype)
    t0 = time.perf_counter()
    if evaluators is None:
        evaluators = _evaluators(
            smooth,
            exact,
            names,
            robust=robust,
            weights=weights,
            truncate=truncate,
            gradient=gradient,
            directions=directions,
            sigma=sigma,
        )
    exact_loss, both, _ = evaluators
    chain = _chain(
        exact_loss,
        names,
        start,
        lower,
        upper,
        dtype,
        steps=steps,
        learning_rate=learning_rate,
        clip=clip,
        eval_every=eval_every,
        patience=patience,
        stall=stall,
        gradient=gradient,
        directions=directions,
        progress=progress,
        deadline=deadline,
    )
    root = jax.random.key(seed)
    # the point goes in as a host array: the optimiser's output lives on the devices' mesh, and a
    # changed input sharding would compile the objective a second time (measured 4.4 s each)
    result = _drive(
        [chain], lambda points: [both(np.asarray(lg), jax.random.fold_in(root, it)) for _, lg, it in points]
    )
    return result[0]._replace(wall_s=time.perf_counter() - t0)


def _drive(chains, evaluate):
    """Run generator ``chains`` (`_chain`) in lockstep: each round ``evaluate`` gets the list of
    (chain index, log point, iteration) of every chain still running and returns their (value,
    gradient) pairs in order. Returns each chain's `TuneResult`."""
    pending, done = {}, {}
    for i, chain in enumerate(chains):
        pending[i] = next(chain)
    while pending:
        order = list(pending)
        answers = evaluate([(i, *pending[i]) for i in order])
        for i, answer in zip(order, answers, strict=True):
            try:
                pending[i] = chains[i].send(answer)
            except StopIteration as stop:
                done[i] = stop.value
                del pending[i]
    return [done[i] for i in range(len(chains))]


def _chain(
    exact_loss,
    names,
    start,
    lower,
    upper,
    dtype,
    *,
    steps,
    learning_rate,
    clip,
    eval_every,
    patience,
    gradient,
    directions,
    progress,
    deadline=None,
    stall=None,
):
    """One tuner chain as a generator: it yields (log point, iteration) and is sent back that
    point's (value, gradient); it returns its `TuneResult` (`_drive` runs chains). ``deadline``:
    see `autotune` (the time between a yield and its answer is the iteration's duration)."""
    # the objective is normalised by its starting value: Adam is scale-free, but clipping is not
    log_g = jnp.log(jnp.asarray([start[n] for n in names], dtype=dtype))
    log_g = jnp.clip(log_g, lower, upper)
    asked = time.perf_counter()
    first = yield log_g, 0  # the first iteration's evaluation, its value the scale
    took = time.perf_counter() - asked  # compiling included: the first is the longest
    v0 = first[0]
    scale = float(v0) if np.isfinite(float(v0)) and float(v0) > 0 else 1.0
    optimiser = optax.chain(optax.clip_by_global_norm(clip), optax.adam(learning_rate))
    state = optimiser.init(log_g)
    best = (float("inf"), None)
    history, n_grad, n_exact, stale, stalled = [], 1, 0, 0, 0
    previous = None  # the last accepted point, for backing off a bad step
    best_smooth, step_scale = float("inf"), 1.0
    bar = aj.progress.bar(steps, desc="gradient tuner", unit="iteration", quiet=not progress)
    for it in range(steps):
        if it > 0 and deadline is not None and time.perf_counter() + took > deadline:
            break  # the next iteration would end past the time given
        asked = time.perf_counter()
        value, grad = first if it == 0 else (yield log_g, it)
        if it > 0:
            took = time.perf_counter() - asked
        n_grad += it > 0
        gains = dict(zip(names, np.exp(np.asarray(log_g, dtype=float)).tolist(), strict=True))
        finite = bool(np.isfinite(float(value)) and jnp.all(jnp.isfinite(grad)))
        row = {"iteration": it, "smooth_objective": float(value), "gains": gains, "exact_objective": None}
        if gradient == "smoothing" and finite:  # the value is already the exact one, on the same runs
            row["exact_objective"] = float(value)
            if float(value) < best[0]:
                best, stale, stalled = (float(value), gains), 0, 0
            else:
                stalled += 1
                stale += it % eval_every == 0
        elif gradient == "smoothing":
            stalled += 1
        elif finite and (it % eval_every == 0 or it == steps - 1):
            exact_value = float(exact_loss(jnp.exp(log_g)))
            n_exact += 1
            row["exact_objective"] = exact_value
            if np.isfinite(exact_value) and exact_value < best[0]:
                best, stale = (exact_value, gains), 0
            else:
                stale += 1
        history.append(row)
        exact_txt = f", exact {row['exact_objective']:.4g}" if row["exact_objective"] is not None else ""
        bar.set_postfix_str(f"smooth {float(value):.4g}{exact_txt}", refresh=False)
        bar.update(1)
        if stale >= patience or (stall is not None and stalled >= stall):
            break
        # the forward value is the whole run's (only the gradient is truncated): a step that raised
        # it (by more than its 2 % scatter) or left it non-finite is taken back half way and the step
        # size halved. The point it came from is not run again: on the same runs its value is the
        # one already had, and a rerun only to draw new directions cost a round after every
        # rejected step (8 of the default tune's 24 rounds, 2026-12-24)
        if not finite or float(value) > 1.02 * best_smooth:
            if previous is None:
                break  # no finite point to back off to
            log_g, step_scale = previous + 0.5 * (log_g - previous), 0.5 * step_scale
            continue
        best_smooth, previous = float(value), log_g
        updates, state = optimiser.update(grad / scale, state, log_g)
        log_g = optax.apply_updates(log_g, step_scale * updates)  # updates: one array, like log_g
        log_g = jnp.clip(log_g, lower, upper)  # `tuning.objective.BOUNDS`
    bar.close()
    if best[1] is None:
        raise aj.ParameterError("start", start, "gains whose exact-mode runs stay finite")
    evaluations = {"gradients": n_grad, "exact": n_exact}
    if gradient == "smoothing":  # no surrogate gradients: each iteration is 2 K + 1 exact evaluations
        evaluations = {"gradients": 0, "exact": n_grad * (2 * directions + 1)}
    points = tuple((row["exact_objective"], row["gains"]) for row in history if row["exact_objective"] is not None)
    return TuneResult(best[1], best[0], history, evaluations, 0.0, points=(points,))


def raced(
    smooth: Prepared,
    exact: Prepared,
    start: dict,
    *,
    starts: int = 1,
    steps: int = 30,
    seed: int = 0,
    race_fraction: float = RACE_FRACTION,
    progress: bool = True,
    deadline: float | None = None,
    origins=None,
    race_directions: int | None = None,
    **options,
) -> TuneResult:
    """`autotune` from ``starts`` independent chains: each runs ``race_fraction`` of ``steps``
    with its own smoothing directions (seeds ``seed``, ``seed`` + 1, ...), the one with the best
    exact objective on ``exact`` continues from its best point for the rest (a fresh seed). One
    chain of the smoothing tuner is a sample of a random search path: on the default problem with
    Q_eff tuned, single chains from the same start ended at 0.02-0.05 x ZN for some seeds and at
    0.86-1.2 x ZN for others (a basin at Q_eff ~ 40), and the basins part within the first third
    of the iterations. A race needs 2 iterations per chain (the first is the common start), so
    below that (fewer than 6 ``steps`` at a third) one chain runs. ``race_fraction`` 1: every
    chain runs all ``steps`` and none goes on (the best is the best of any chain; ``points`` keeps
    each chain's for a final pick among them). ``deadline``: as `autotune`'s,
    over the race and what follows it. ``origins``: each chain's start, a list of ``starts``
    dicts over ``start``'s names (None: every chain at ``start``). ``race_directions``: with the
    smoothing gradient, the antithetic pairs of the race's iterations (None: ``directions``, as
    the continuation's), so that more chains race at the cost of fewer: the race only has to
    tell the basins apart. ``options``: `autotune`'s. Evaluations add up over every chain."""
    if not (isinstance(starts, int) and starts >= 1):
        raise aj.ParameterError("starts", starts, "a whole number of tuner chains >= 1")
    if not (0.0 < race_fraction <= 1.0):
        raise aj.ParameterError("race_fraction", race_fraction, "a fraction of the steps in (0, 1]")
    _check_stall(options.get("stall"))
    _check_directions(options.get("gradient", "reverse"), options.get("directions", SMOOTHING_DIRECTIONS))
    if race_directions is not None:
        _check_directions("smoothing", race_directions)
    origins = [dict(start)] * starts if origins is None else list(origins)
    if len(origins) != starts or any(set(o) != set(start) for o in origins):
        raise aj.ParameterError("origins", origins, f"{starts} starting points over {', '.join(start)}")
    origins = [{n: float(o[n]) for n in start} for o in origins]  # in the start's order
    race = race_length(steps, starts, race_fraction)
    if race == 0:
        return autotune(
            smooth, exact, origins[0], steps=steps, seed=seed, progress=progress, deadline=deadline, **options
        )
    t0 = time.perf_counter()
    # one compilation for every chain (each would otherwise trace and compile its own objective)
    defaults = {k: v.default for k, v in inspect.signature(autotune).parameters.items()}
    chosen = {
        k: options.get(k, defaults[k]) for k in ("robust", "weights", "truncate", "gradient", "directions", "sigma")
    }
    evaluators = _evaluators(smooth, exact, tuple(start), **chosen)
    if chosen["gradient"] == "smoothing":  # every chain's probes in one call per round
        few = race_directions is not None and race_directions != chosen["directions"]
        racing = _evaluators(smooth, exact, tuple(start), **(chosen | {"directions": race_directions})) if few else None
        chains = _lockstep(
            exact,
            origins,
            racing or evaluators,
            starts=starts,
            steps=race,
            seed=seed,
            progress=progress,
            deadline=deadline,
            **(options | {"directions": race_directions} if few else options),
        )
    else:
        chains = [
            autotune(
                smooth,
                exact,
                origins[k],
                steps=race,
                seed=seed + k,
                progress=progress,
                evaluators=evaluators,
                deadline=deadline,
                **options,
            )
            for k in range(starts)
        ]
    options = dict(options, evaluators=evaluators)
    winner = min(chains, key=lambda r: r.objective)
    parts, history = list(chains), [dict(row, chain=chains.index(winner)) for row in winner.history]
    best = winner
    points = [c.points[0] for c in chains]
    per = (time.perf_counter() - t0) / race  # a race iteration's time (compiling included)
    if steps > race and (deadline is None or time.perf_counter() + per < deadline):
        rest = autotune(
            smooth,
            exact,
            winner.gains,
            steps=steps - race,
            seed=seed + starts,
            progress=progress,
            deadline=deadline,
            **options,
        )
        parts.append(rest)
        points[chains.index(winner)] += rest.points[0]
        history += [dict(row, iteration=row["iteration"] + len(history), chain="continued") for row in rest.history]
        best = min((winner, rest), key=lambda r: r.objective)
    evaluations = {k: sum(r.evaluations[k] for r in parts) for k in winner.evaluations}
    return TuneResult(
        best.gains,
        best.objective,
        history,
        evaluations,
        time.perf_counter() - t0,
        tuple(r.objective for r in chains),
        tuple(points),
    )


def _lockstep(exact: Prepared, origins, evaluators, *, starts, steps, seed, progress, deadline=None, **options):
    """``starts`` smoothing chains of ``steps`` from ``origins`` (seeds ``seed``, ``seed`` + 1, ...), every
    round's probes of every chain one vmapped call (the batch padded to ``starts`` chains with
    copies, so that one compilation serves every round): as many calls as one chain makes; once
    the others have stalled (``stall``), the last one's probes alone, in the one-chain program.
    Each chain's numbers are those it has run alone."""
    t0 = time.perf_counter()
    defaults = {k: v.default for k, v in inspect.signature(autotune).parameters.items()}
    opts = {
        k: options.get(k, defaults[k])
        for k in ("learning_rate", "clip", "eval_every", "patience", "stall", "directions")
    }
    names = tuple(origins[0])
    lower, upper = (jnp.asarray(b, exact.initial.dtype) for b in log_bounds(names))
    exact_loss, single, many = evaluators
    chains = [
        _chain(
            exact_loss,
            names,
            origins[k],
            lower,
            upper,
            exact.initial.dtype,
            steps=steps,
            gradient="smoothing",
            progress=progress and k == 0,
            deadline=deadline,
            **opts,
        )
        for k in range(starts)
    ]
    roots = [jax.random.key(seed + k) for k in range(starts)]

    def evaluate(points):
        if len(points) == 1 < starts:  # the others stalled: the one chain's own program (the continuation's)
            i, lg, it = points[0]
            return [single(np.asarray(lg), jax.random.fold_in(roots[i], it))]
        rows = points + [points[-1]] * (starts - len(points))  # a fixed batch: one compilation
        x = np.stack([np.asarray(lg) for _, lg, _ in rows])
        keys = np.stack([np.asarray(jax.random.key_data(jax.random.fold_in(roots[i], it))) for i, _, it in rows])
        values, grads = many(x, keys)
        return [(values[j], grads[j]) for j in range(len(points))]

    results = _drive(chains, evaluate)
    return [r._replace(wall_s=time.perf_counter() - t0) for r in results]


def _check_directions(gradient: str, directions) -> None:
    if gradient == "smoothing" and not (isinstance(directions, int) and directions >= 1):
        raise aj.ParameterError("directions", directions, "at least 1 direction")


def _check_stall(stall) -> None:
    if stall is not None and not (isinstance(stall, int | np.integer) and not isinstance(stall, bool) and stall >= 1):
        raise aj.ParameterError("stall", stall, "a whole number of iterations >= 1, or None (no stopping on a stall)")


def _evaluators(
    smooth: Prepared, exact: Prepared, names: tuple, *, robust, weights, truncate, gradient, directions, sigma
):
    """(exact objective of SI values, (log values, key) -> (value, gradient)), jitted: what an
    `autotune` chain evaluates (see its arguments)."""

    def loss(values, prep, truncate=None):
        return objective(prep, names, values, robust=robust, weights=weights, truncate=truncate)

    exact_loss = jax.jit(lambda values: loss(values, exact))
    if gradient == "smoothing":
        f = lambda lg: loss(jnp.exp(lg), exact)  # noqa: E731
        smoothed = jax.jit(smoothed_gradient(f, directions=directions, sigma=sigma))
        many = jax.jit(smoothed_gradients(f, directions=directions, sigma=sigma))
        return exact_loss, smoothed, many
    ad = jax.jit(value_and_gradient(lambda lg: loss(jnp.exp(lg), smooth, truncate), gradient))
    return exact_loss, lambda lg, key: ad(lg), None


def time_rounds(
    exact: Prepared,
    start: dict,
    *,
    starts: int = 1,
    robust: str = "mean",
    seed: int = 0,
    directions: int = SMOOTHING_DIRECTIONS,
    race_directions: int | None = None,
) -> dict:
    """What one iteration of the smoothing tuner costs on this machine: each of its two programs
    (``starts`` chains in lockstep, the race's, of ``race_directions`` pairs (None:
    ``directions``), and one chain, the continuation's; one if ``starts`` is 1) compiled and run
    once on ``exact`` (the selecting runs) from ``start``.
    Returns {'race_s', 'single_s': seconds per iteration (the call less its tracing, lowering and
    compiling, as `afmjax.compiles` counts them), 'compile_s': those, 'trajectory_steps': of one
    chain's iteration}."""
    names = tuple(start)

    def many(pairs):
        return _evaluators(
            None,
            exact,
            names,
            robust=robust,
            weights=(0.0, 0.0, 0.0),
            truncate=None,
            gradient="smoothing",
            directions=pairs,
            sigma=0.1,
        )[2]

    programs = {"race_s": many(race_directions or directions), "single_s": many(directions)}
    x = np.log(np.asarray([[start[n] for n in names]], dtype=exact.initial.dtype))
    out, compile_s = {}, 0.0
    for label, chains in (("race_s", starts), ("single_s", 1)):
        if label == "race_s" and starts == 1:
            continue
        keys = np.stack([np.asarray(jax.random.key_data(jax.random.key(seed + k))) for k in range(chains)])
        points = np.repeat(x, chains, axis=0)
        with aj.compiles.counting() as counted:
            t0 = time.perf_counter()
            jax.block_until_ready(programs[label](points, keys))
            first = time.perf_counter() - t0
        overhead = counted.compile_s + counted.trace_s + counted.lower_s
        out[label] = max(first - overhead, 0.0)
        compile_s += overhead
    out.setdefault("race_s", out["single_s"])
    return out | {"compile_s": compile_s, "trajectory_steps": (2 * directions + 1) * evaluation_steps(exact)}


def race_length(steps: int, starts: int, race_fraction: float = RACE_FRACTION) -> int:
    """Iterations each of `raced`'s ``starts`` chains runs before the best goes on (0: one chain)."""
    race = int(round(steps * race_fraction))
    return race if starts > 1 and race >= 2 else 0


def raced_iterations(steps: int, starts: int, race_fraction: float = RACE_FRACTION) -> int:
    """Iterations `raced` runs in all, every chain counted."""
    return steps + (starts - 1) * race_length(steps, starts, race_fraction)
