"""XLA's CPU backend told to compile each step loop as one function, without fused multiply-adds.

Nothing here runs on import: `configure_xla` sets the options, and the ``afmjax`` console
script, the test suite and the experiments call it first thing. A Python user who wants the
same speed calls it before the first JAX computation::

    import afmjax
    afmjax.configure_xla()

Why. XLA's CPU runtime runs a while loop (every `simulate` is one) as a sequence of separately
dispatched kernels per step unless the loop moves fewer bytes than a small threshold; such a
loop is compiled into one function that runs its steps back to back. A simulation step is a
few dozen small kernels, so the dispatch is most of its time (the benchmarks in
``experiments/bench_tuning.py`` measure both settings side by side). Compiled whole, LLVM
fuses a multiply into a following add wherever the two meet in the one function, so where they
meet depends on the rest of the program, and a trajectory's last bits would depend on what
else was compiled with it (afmjax guarantees bit-identity between, e.g., the tuner's
observation and the full one). The instruction set is therefore capped at AVX (x86-64), which
has no FMA: every multiply and add rounds as written, whatever the program around it.

The options are entries of ``XLA_FLAGS``, which XLA reads once, when JAX starts its backend, and
they apply to every JAX program in the process. `configure_xla` leaves the flags alone off
x86-64, where the user's ``XLA_FLAGS`` already sets ``xla_backend_extra_options`` or
``xla_cpu_max_isa``, or where ``AFMJAX_XLA_LOOPS`` is 'off'. JAX has no public call that says
whether its backend has started; `backend_started` asks its internal module, and where that is
missing assumes it has not.
"""

from __future__ import annotations

import os
import platform
import warnings

__all__ = ["configure_xla", "hoist_loops", "in_effect", "options", "backend_started", "ENV", "BYTE_THRESHOLD"]

ENV = "AFMJAX_XLA_LOOPS"
# 1 PB: no loop that fits one machine moves as much, so every loop without an Eigen call is
# compiled whole.
BYTE_THRESHOLD = 10**15
_OFF = ("0", "off", "no", "false")
_X86 = ("x86_64", "amd64")


def options(machine: str | None = None) -> list[str]:
    """The ``XLA_FLAGS`` entries afmjax adds on a ``machine`` (default `platform.machine`):
    none off x86-64, where the FMA cap has no equivalent and loops stay as XLA makes them."""
    machine = (machine or platform.machine()).lower()
    if machine not in _X86:
        return []
    return [
        f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={BYTE_THRESHOLD}",
        "--xla_cpu_max_isa=AVX",
    ]


def backend_started() -> bool:
    """Whether JAX has started its backend in this process (after which ``XLA_FLAGS`` is read)."""
    try:
        from jax._src import xla_bridge  # no public equivalent in JAX
    except ImportError:
        return False
    return bool(xla_bridge.backends_are_initialized())


def hoist_loops(environ=None, machine: str | None = None) -> bool:
    """Add `options` to ``XLA_FLAGS`` in ``environ`` (default `os.environ`) unless JAX's backend
    has started, the flags already hold ``xla_backend_extra_options`` or ``xla_cpu_max_isa``, or
    ``AFMJAX_XLA_LOOPS`` is 'off'.

    Args:
        environ: the environment to edit (default `os.environ`).
        machine: the machine type (default `platform.machine`).

    Returns:
        Whether the options are now in the flags (True also when they already were).
    """
    env = os.environ if environ is None else environ
    flags = env.get("XLA_FLAGS", "")
    want = options(machine)
    if not want:
        return False
    if all(o in flags.split() for o in want):
        return True
    if _declined(env) or backend_started():
        return False
    env["XLA_FLAGS"] = " ".join([flags, *want]).strip()
    return True


def configure_xla() -> bool:
    """Set afmjax's XLA options (`options`) for this process, before its first JAX computation.

    Warns (RuntimeWarning) when JAX's backend has already started, since the options can then no
    longer take effect; does nothing where the user declined them (``AFMJAX_XLA_LOOPS=off``, or
    their own ``xla_backend_extra_options`` / ``xla_cpu_max_isa``) or off x86-64. Returns whether
    the options are in effect."""
    if hoist_loops() or not options() or _declined(os.environ):
        return in_effect()
    warnings.warn(
        "JAX's backend started before afmjax.configure_xla() was called, so afmjax's XLA options are not in "
        "effect (afmjax.xla_loops: loops run several times slower, and numbers can differ in the last bits); "
        "call it before the first JAX computation",
        RuntimeWarning,
        stacklevel=2,
    )
    return False


def in_effect(environ=None) -> bool:
    """Whether every one of `options` is in ``XLA_FLAGS`` (set by `configure_xla`, or by the
    user); False where there are none (off x86-64)."""
    env = os.environ if environ is None else environ
    want, flags = options(), env.get("XLA_FLAGS", "").split()
    return bool(want) and all(o in flags for o in want)


def _declined(env) -> bool:
    """The user turned the options off, or set these XLA options themselves."""
    flags = env.get("XLA_FLAGS", "")
    off = env.get(ENV, "").strip().lower() in _OFF
    return off or "xla_backend_extra_options" in flags or "xla_cpu_max_isa" in flags
