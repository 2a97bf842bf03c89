"""The XLA options afmjax sets on import: every step loop compiled as one function, no FMA."""

import os
import platform
import subprocess
import sys

import pytest

from afmjax import xla_loops

X86 = platform.machine().lower() in ("x86_64", "amd64")

# A loop over a 4096-vector moves ~3 MB, over XLA's default threshold: it is compiled whole only
# with the option; the marker is the attribute XLA's hoisting pass puts on the loop's call.
PROBE = """
import os, sys
import afmjax, tuning
from jax._src import xla_bridge
assert not xla_bridge.backends_are_initialized(), "importing afmjax/tuning started the backend"
import jax, jax.numpy as jnp
f = jax.jit(lambda x: jax.lax.fori_loop(0, 100, lambda i, v: jnp.sin(v) * 1.5, x))
text = f.lower(jnp.ones(4096)).compile().as_text()
print('xla_cpu_small_call="true"' in text, os.environ.get("XLA_FLAGS", ""))
"""


def _probe(**env):
    base = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", xla_loops.ENV)}
    out = subprocess.run([sys.executable, "-c", PROBE], env=base | env, capture_output=True, text=True, check=True)
    hoisted, _, flags = out.stdout.strip().partition(" ")
    return hoisted == "True", flags.split()


@pytest.mark.skipif(not X86, reason="the options are set on x86-64 only")
@pytest.mark.parametrize(
    "env, hoisted",
    [
        ({}, True),
        ({"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}, True),  # the user's flags kept
        ({xla_loops.ENV: "off"}, False),
        ({"XLA_FLAGS": "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=0"}, False),
        ({"XLA_FLAGS": "--xla_cpu_max_isa=AVX2"}, False),  # the user's choice of instructions kept
    ],
)
def test_import_compiles_loops_whole_unless_told_not_to(env, hoisted):
    got, flags = _probe(**env)
    assert got is hoisted
    assert all(o in flags for o in xla_loops.options()) is hoisted
    assert set(env.get("XLA_FLAGS", "").split()) <= set(flags)


def test_options_only_on_x86_and_never_on_a_started_backend():
    assert xla_loops.options("aarch64") == []
    assert xla_loops.hoist_loops({}, machine="arm64") is False
    assert any("max_isa=AVX" in o for o in xla_loops.options("x86_64"))
    import jax.numpy as jnp

    jnp.zeros(1).block_until_ready()  # the backend is up in this process
    env = {"XLA_FLAGS": "--xla_dump_to=/nowhere"}
    assert xla_loops.hoist_loops(env, machine="x86_64") is False
    assert env == {"XLA_FLAGS": "--xla_dump_to=/nowhere"}
    assert xla_loops.hoist_loops({"XLA_FLAGS": " ".join(xla_loops.options("x86_64"))}, machine="x86_64") is True
    assert xla_loops.in_effect({"XLA_FLAGS": " ".join(xla_loops.options())}) is bool(xla_loops.options())
    assert xla_loops.in_effect({"XLA_FLAGS": "--xla_cpu_max_isa=AVX"}) is False


@pytest.mark.skipif(not X86, reason="the options are set on x86-64 only")
@pytest.mark.parametrize("off", [False, True])
def test_importing_after_the_backend_started_warns_unless_turned_off(off):
    code = "import jax.numpy as jnp; jnp.zeros(1).block_until_ready(); import afmjax"
    base = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", xla_loops.ENV)}
    env = base | ({xla_loops.ENV: "off"} if off else {})
    err = subprocess.run([sys.executable, "-W", "always", "-c", code], env=env, capture_output=True, text=True,
                         check=True).stderr  # fmt: skip
    assert ("RuntimeWarning" in err and "import afmjax before the first JAX computation" in err) is not off
