"""Batch gain sweeps: any grid over controller parameters, vmapped in chunks, resumable.

`log_grid` builds the default log-spaced grid. `sweep` evaluates `surface_metrics` for every grid
point in chunks of ``chunk`` points (one compiled function serves every chunk: the last is padded),
splitting each chunk's points over all `jax.devices()` (`afmjax.devices.spread_vmap`). With
``out`` it writes ``meta.json`` (problem, grid, versions) first and each chunk as
``chunk_NNNNN.npz`` atomically (temporary file, then rename): an interrupted sweep rerun with
the same ``out`` loads the finished chunks and computes only the rest; a folder holding another
sweep is refused. A progress bar goes to stderr. `regimes` labels each point settled,
oscillating, probe loss or diverged.
"""

from __future__ import annotations

import io
import json
import os
import platform
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

import afmjax as aj

from .objective import METRICS, budget_at, combine, over_envelope, points_metrics, surface_metrics, with_gains
from .problem import Prepared, problem_dict

__all__ = ["log_grid", "sweep", "objectives", "run_chunk", "regimes", "REGIMES"]

REGIMES = ("settled", "oscillating", "probe loss", "diverged")


def log_grid(**axes) -> tuple[tuple, np.ndarray]:
    """``name=(low, high, n)`` per axis -> (names, (points, axes) values), log-spaced, the first
    axis slowest."""
    names = tuple(axes)
    for name, (lo, hi, n) in axes.items():
        if not (0 < lo < hi and int(n) >= 1):
            raise aj.ParameterError(name, (lo, hi, n), "0 < low < high and n >= 1")
    mesh = np.meshgrid(*(np.geomspace(lo, hi, int(n)) for lo, hi, n in axes.values()), indexing="ij")
    return names, np.stack([m.ravel() for m in mesh], axis=1)


def _meta(prep: Prepared, names, values):
    return {
        "problem": problem_dict(prep.problem),
        "mode": prep.mode,
        "replicas": prep.replicas,
        "replica_offset": prep.replica_offset,
        "replica_noise": prep.noise,
        "temperature_k": float(prep.params.temperature),
        "detector_noise_m_per_rthz": float(prep.params.detector_noise),
        "names": list(names),
        "grid": np.asarray(values).tolist(),
        "metrics": list(METRICS),
        "versions": {"afmjax": aj.__version__, "jax": jax.__version__, "python": platform.python_version()},
    }


def sweep(
    prep: Prepared,
    names: Sequence[str],
    values: np.ndarray,
    *,
    chunk: int = 64,
    out: str | None = None,
    progress: bool = True,
    max_chunks: int | None = None,
    devices: Sequence | None = None,
    client: object | None = None,
) -> tuple[np.ndarray, dict]:
    """The closed-loop metrics of every point of a gain grid, in chunks that are kept and resumed.

    Args:
        prep: the prepared (and replicated) problem (`tuning.prepare`, `tuning.replicate`).
        names: the `afmjax.Control` fields the grid sets.
        values: the grid, (points, len(names)), SI.
        chunk: points per vmapped chunk (the last one padded: one compiled function).
        out: a folder where each finished chunk is written atomically; a rerun loads them.
        progress: a bool or a tqdm bar over chunks.
        max_chunks: stop after this many chunks computed now (as an interruption would).
        devices: where the chunks are split (default all `jax.devices()`).
        client: a `distributed.Client`: each chunk runs as a task on its workers (`run_chunk`),
            which write the chunk files themselves (``out`` must be a folder they all see); a
            task whose worker dies is rerun elsewhere.

    Returns:
        (metrics, stats): metrics (points, surfaces, `METRICS`), NaN for chunks not done;
            stats ``{"computed": chunks computed now, "loaded": chunks read from out}``.
    """
    values = np.asarray(values, dtype=float)
    if values.ndim != 2 or values.shape[1] != len(names):
        raise aj.ParameterError("values", values.shape, f"(points, {len(names)})")
    devices = list(jax.devices() if devices is None else devices)
    chunk = max(1, int(chunk))  # the unit of work and of the files, whatever the devices
    n_chunks = -(-values.shape[0] // chunk)
    meta = json.loads(json.dumps(_meta(prep, names, values) | {"chunk": chunk}))  # as it reads back
    if out is not None:
        os.makedirs(out, exist_ok=True)
        path = os.path.join(out, "meta.json")
        if os.path.exists(path):
            with open(path) as fh:
                old = json.load(fh)
            ignored = {"versions": None, "provenance": None, "chunk": None}
            if old | ignored != meta | ignored:
                raise aj.ParameterError("out", out, "an empty folder or one holding this same sweep")
            if old.get("chunk", chunk) != chunk:
                raise aj.ParameterError(
                    "chunk",
                    chunk,
                    f"{old['chunk']}, the chunk of the sweep in {out} (its finished chunks are kept by that size)",
                )
        else:
            record = meta | {"provenance": aj.provenance.provenance(params=prep.params)}
            aj.interrupt.write_atomic(path, json.dumps(record, default=float).encode())

    n_surfaces = prep.initial.shape[0] // prep.replicas  # metrics are replica means per surface
    results = np.full((values.shape[0], n_surfaces, len(METRICS)), np.nan)
    stats = {"computed": 0, "loaded": 0}
    bar = (
        progress
        if not isinstance(progress, bool)
        else aj.progress.bar(n_chunks, desc="sweep", unit="chunk", quiet=not progress)
    )
    todo = []
    # the last chunk is padded to the chunk's size so that every chunk runs one compiled shape;
    # a sweep of one chunk has no other shape to share, so it runs its own points only (a
    # 256-point grid at --chunk 512 ran twice its work; the values do not depend on the batch)
    size = chunk if n_chunks > 1 else values.shape[0]
    for i in range(n_chunks):
        rows = slice(i * chunk, min((i + 1) * chunk, values.shape[0]))
        file = os.path.join(out, f"chunk_{i:05d}.npz") if out is not None else None
        if file is not None and os.path.exists(file):
            results[rows] = np.load(file)["metrics"]
            stats["loaded"] += 1
            bar.update(1)
        else:
            block = np.zeros((size, len(names)))
            block[: rows.stop - rows.start] = values[rows]
            block[rows.stop - rows.start :] = values[rows.start]  # padding: a valid point, dropped
            todo.append((rows, block, file))
    if max_chunks is not None:
        todo = todo[:max_chunks]

    def finished(rows, metrics):
        results[rows] = metrics
        stats["computed"] += 1
        if out is not None:
            aj.interrupt.saving(
                f"{stats['computed'] + stats['loaded']} of {n_chunks} chunks in {out}; the same command resumes"
            )
        bar.update(1)

    token = json.dumps(meta, sort_keys=True)
    if client is None:
        for rows, block, file in todo:
            finished(rows, run_chunk(prep, names, block, rows.stop - rows.start, file, token=token, devices=devices))
    else:
        from distributed import as_completed

        # the problem travels once to every worker; each chunk is one task that writes its own file
        shared = client.scatter(prep, broadcast=True)
        x64 = bool(jax.config.jax_enable_x64)  # part of what the computation is: the workers follow
        futures = {
            client.submit(
                run_chunk,
                shared,
                names,
                block,
                rows.stop - rows.start,
                file,
                token=token,
                x64=x64,
                key=f"afmjax-chunk-{i}-{hash(token)}",
                pure=False,
                retries=3,
            ): rows
            for i, (rows, block, file) in enumerate(todo)
        }
        for future in as_completed(futures):
            finished(futures[future], future.result())
        if out is not None:
            _remove_debris(out)
    if isinstance(progress, bool):
        bar.close()
    return results, stats


def _remove_debris(out: str) -> None:
    """Remove the temporary files of chunk writes that a killed worker left (every chunk is done,
    each rewritten by the task's retry: no write is in progress)."""
    for name in os.listdir(out):
        if name.startswith("chunk_") and ".npz.tmp" in name:
            try:
                os.remove(os.path.join(out, name))
            except FileNotFoundError:
                pass


def objectives(prep: Prepared, names, values, *, robust: str = "mean", chunk: int = 64, out=None, progress=True):
    """The robust objective (`tuning.objective.combine`, each part under its own budget, over the
    envelope as every tuner selects) of every point of ``values`` (points, len(names)) by one
    `sweep` of ``prep`` and one of its envelope's corner (kept in ``out``/envelope): (objective
    (points,), inf where a run is not finite; the problem's metrics, the corner's or None)."""
    swept = []

    def scores(p):
        folder = out if p is prep or out is None else os.path.join(out, "envelope")
        swept.append(sweep(p, names, values, chunk=chunk, out=folder, progress=progress)[0])
        kind = prep.problem.objective
        value = [float(combine(m, robust=robust, budget=budget_at(p, prep), objective=kind)) for m in swept[-1]]
        return np.where([np.all(np.isfinite(m)) for m in swept[-1]], value, np.inf)

    value = over_envelope(prep, scores)
    return np.asarray(value, dtype=float), swept[0], swept[1] if len(swept) > 1 else None


_EVALUATORS = {}  # compiled chunk evaluators of this process, by sweep


def run_chunk(
    prep: Prepared,
    names,
    block,
    n_valid: int,
    file: str | None = None,
    *,
    token: str = "",
    devices=None,
    x64: bool | None = None,
) -> np.ndarray:
    """Metrics of the first ``n_valid`` points of one chunk ``block`` (chunk, len(names)), written
    atomically to ``file`` when given: the unit of work of `sweep`, in this process or on a Dask
    worker (which compiles the chunk's function once per sweep, ``token``). ``x64``: the
    ``jax_enable_x64`` setting of the process that planned the sweep (a worker adopts it)."""
    if x64 is not None and bool(jax.config.jax_enable_x64) != x64:
        jax.config.update("jax_enable_x64", x64)
        _EVALUATORS.clear()
    devices = list(jax.devices() if devices is None else devices)
    # the step's vectors along the wider batch: a device's points inside each run
    # (`points_metrics`) where they outnumber a point's runs, else each point's runs inside a
    # vmap over the points (the same numbers either way; measured by hand on a family problem of
    # 24 runs a point: 4 points a device 3x slower inside, 32 a device 1.1x faster; replicated
    # single scans in `experiments/bench_sweep.py`)
    inside = -(-block.shape[0] // len(devices)) >= prep.initial.shape[0]
    key = (token, tuple(names), len(devices), inside)
    if key not in _EVALUATORS:
        _EVALUATORS.clear()  # one sweep at a time keeps its function
        # the chunk's points split over the devices (padded to a multiple of their number)
        if inside:
            rows = lambda vs: points_metrics(prep, names, vs)  # noqa: E731
            _EVALUATORS[key] = jax.jit(aj.devices.spread_batch(rows, devices=devices))
        else:
            one = lambda v: surface_metrics(prep, with_gains(prep.control, names, v), by_surface=True)  # noqa: E731
            _EVALUATORS[key] = jax.jit(aj.devices.spread_vmap(one, devices=devices))
    x = jnp.asarray(block, dtype=prep.initial.dtype)
    # at least 2 points per device: XLA compiles a batch of one as scalars, a program of its own
    # (measured: ~2e-4 relative apart from the same point in a batch, amplified by the orbit)
    short = 2 * len(devices) - x.shape[0]
    if short > 0:
        x = jnp.concatenate([x, jnp.repeat(x[-1:], short, axis=0)])
    metrics = np.asarray(_EVALUATORS[key](x), dtype=float)[:n_valid]
    if file is not None:
        buf = io.BytesIO()
        np.savez(buf, metrics=metrics, values=np.asarray(block)[:n_valid])
        aj.interrupt.write_atomic(file, buf.getvalue())
    return metrics


def regimes(metrics, setpoint_nm: float) -> np.ndarray:
    """Per point, the worst regime over its surfaces, as an index into `REGIMES`: diverged (not
    finite), probe loss (> 5 % of the run), oscillating (the estimate's late spread > 1 % of A_r),
    else settled."""
    m = np.asarray(metrics)
    bad = ~np.all(np.isfinite(m), axis=-1)
    lost = m[..., 2] > 0.05
    osc = m[..., 4] > 0.01 * setpoint_nm
    per = np.where(bad, 3, np.where(lost, 2, np.where(osc, 1, 0)))
    return per.max(axis=-1)
