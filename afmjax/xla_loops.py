"""XLA's CPU backend told to compile each step loop as one function, without fused multiply-adds
(set when afmjax is imported).

XLA's CPU runtime runs a while loop (every `simulate` is one) as a sequence of separately
dispatched kernels per step, ~20 ns each, unless the loop moves fewer bytes than a small
threshold: such a loop is compiled into one function that runs its steps back to back. A
simulation step is a few dozen small kernels, so the dispatch is most of its time: with every
loop compiled whole, one closed-loop trajectory measured 808 -> 82 ns per step and the
tuner's batch of 256 27.6 -> 14.0 ns per trajectory-step (2-core machine,
`experiments/bench_tuning.py`).

Compiled whole, LLVM fuses a multiply into a following add (one rounding instead of two)
wherever the two meet in the one function, so where they meet depends on the rest of the
program: the same trajectory then differed by an ulp between program variants that afmjax
guarantees to agree bit for bit (the tuner's observation and the full one, the batched and the
packed layouts, a run with and without the reference detector). The instruction set is
therefore capped at AVX (x86-64), which has no FMA: every multiply and add rounds as written,
whatever the program around it. The cap cost the sweep 1.7x while each of its runs gathered
its own surface (AVX2 has vector gathers, AVX not); the sweep now holds each surface constant
over its points (`tuning.surface_metrics(..., by_surface=True)`).

The options are entries of ``XLA_FLAGS``, which XLA reads once, when JAX starts its backend
(the first computation). `hoist_loops` appends them there, and does nothing where the backend has
already started, where the user's ``XLA_FLAGS`` already sets ``xla_backend_extra_options`` or
``xla_cpu_max_isa``, or where ``AFMJAX_XLA_LOOPS`` is 'off' (XLA's own defaults). They apply to
every JAX program in the process, the user's too; a loop that calls Eigen (large matrix
products) is never hoisted.
"""

from __future__ import annotations

import os
import platform
import warnings

__all__ = ["hoist_loops", "in_effect", "options", "ENV", "BYTE_THRESHOLD"]

ENV = "AFMJAX_XLA_LOOPS"
# 1 PB: no loop that fits one machine moves as much, so every loop without an Eigen call is
# compiled whole.
BYTE_THRESHOLD = 10**15
_OFF = ("0", "off", "no", "false")
_X86 = ("x86_64", "amd64")


def options(machine: str | None = None) -> list[str]:
    """The ``XLA_FLAGS`` entries afmjax adds on a ``machine`` (default `platform.machine`):
    none off x86-64, where the FMA cap has no equivalent here and loops stay as XLA makes them."""
    machine = (machine or platform.machine()).lower()
    if machine not in _X86:
        return []
    return [f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={BYTE_THRESHOLD}",
            "--xla_cpu_max_isa=AVX"]  # fmt: skip


def hoist_loops(environ=None, machine: str | None = None) -> bool:
    """Add `options` to ``XLA_FLAGS`` in ``environ`` (default `os.environ`) unless JAX's backend
    has started, the flags already hold ``xla_backend_extra_options`` or ``xla_cpu_max_isa``, or
    ``AFMJAX_XLA_LOOPS`` is 'off'. Returns whether the options are now in the flags (True also
    when they already were)."""
    env = os.environ if environ is None else environ
    flags = env.get("XLA_FLAGS", "")
    want = options(machine)
    if not want:
        return False
    if all(o in flags.split() for o in want):
        return True
    if _declined(env):
        return False
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        return False
    env["XLA_FLAGS"] = " ".join([flags, *want]).strip()
    return True


def in_effect(environ=None) -> bool:
    """Whether every one of `options` is in ``XLA_FLAGS`` (set on import, or by the user); False
    where there are none (off x86-64)."""
    env = os.environ if environ is None else environ
    want, flags = options(), env.get("XLA_FLAGS", "").split()
    return bool(want) and all(o in flags for o in want)


def _declined(env) -> bool:
    """The user turned the options off, or set these XLA options themselves."""
    flags = env.get("XLA_FLAGS", "")
    off = env.get(ENV, "").strip().lower() in _OFF
    return off or "xla_backend_extra_options" in flags or "xla_cpu_max_isa" in flags


def _on_import() -> None:
    if hoist_loops() or not options() or _declined(os.environ):
        return
    warnings.warn("JAX's backend started before afmjax was imported, so afmjax's XLA options are not in effect "
                  "(afmjax.xla_loops: loops run several times slower, and numbers can differ in the last bits); "
                  "import afmjax before the first JAX computation", RuntimeWarning, stacklevel=3)  # fmt: skip


_on_import()
