"""The machine and versions that every experiment records next to its numbers."""

from __future__ import annotations

import importlib
import json
import os
import platform
import subprocess
import time


def machine_info(*modules: str) -> dict:
    """Platform, CPU count, Python, the time, and the version of each module named (jax, numpy,
    afmjax by default; more by name, e.g. 'numba')."""
    info = dict(
        machine=platform.platform(),
        processor=platform.processor(),
        cpus=os.cpu_count(),
        python=platform.python_version(),
        time=time.strftime("%Y-%m-%d %H:%M:%S"),
    )
    for name in ("jax", "numpy", "afmjax", *modules):
        info[name] = importlib.import_module(name).__version__
    info["xla_flags"] = os.environ.get("XLA_FLAGS", "")  # afmjax's own once `afmjax.configure_xla` ran
    return info


def best_wall(fn, repeat: int) -> float:
    """The shortest wall time [s] of ``repeat`` calls of ``fn`` (each waited for: JAX dispatches
    asynchronously); compile before, so that no call pays for it."""
    import jax

    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


# afmjax's XLA options (`afmjax.xla_loops`: loops compiled whole, no FMA), then XLA's defaults
XLA_SETTINGS = ("afmjax", "xla-default")


def xla_env(setting: str) -> dict:
    """This process's environment for a child benchmark run under ``setting`` (`XLA_SETTINGS`):
    afmjax's options taken out of ``XLA_FLAGS`` (this process may have set them, and a child
    inherits its environment), then left to the child's `afmjax.configure_xla` or declined."""
    from afmjax.xla_loops import ENV, options

    if setting not in XLA_SETTINGS:
        raise ValueError(f"XLA setting {setting!r}: one of {', '.join(XLA_SETTINGS)}")
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if f not in options())
    return os.environ | {"XLA_FLAGS": flags, ENV: "on" if setting == "afmjax" else "off"}


RESULTS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "results")


def results_path(name: str) -> str:
    """Where an experiment writes its record ``name`` by default: the repository's results/."""
    return os.path.join(RESULTS, name)


def save_record(path: str, record: dict) -> None:
    """Write an experiment's ``record`` (its numbers, settings and `machine_info`) as JSON."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as fh:
        json.dump(record, fh, indent=2, default=float)


def tree_commit(tree: str) -> str:
    """A source tree's git commit (with a + where it has changes not committed), or '?': what a
    benchmark that runs several trees side by side names each by."""
    run = lambda *a: subprocess.run(["git", "-C", tree, *a], capture_output=True, text=True)  # noqa: E731
    head = run("rev-parse", "--short", "HEAD")
    if head.returncode:
        return "?"
    dirty = run("status", "--porcelain", "--untracked-files=no").stdout.strip()
    return head.stdout.strip() + ("+" if dirty else "")


def side_by_side(trees: dict, repeat: int, measure) -> dict:
    """``measure(tree)`` ``repeat`` times for every tree of ``trees`` ({name: folder}), the
    trees interleaved so that a slow spell of the machine hits each alike: {name: [results]}."""
    out = {name: [] for name in trees}
    for _ in range(repeat):
        for name, tree in trees.items():
            out[name].append(measure(tree))
    return out
