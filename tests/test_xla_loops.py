"""afmjax's XLA options, set by an explicit call (`afmjax.configure_xla`), never by importing:
every step loop compiled as one function, no FMA."""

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
before = os.environ.get("XLA_FLAGS", "")
import afmjax, tuning
assert os.environ.get("XLA_FLAGS", "") == before, "importing afmjax/tuning changed XLA_FLAGS"
assert not afmjax.xla_loops.backend_started(), "importing afmjax/tuning started the backend"
if sys.argv[1] == "configure":
    afmjax.configure_xla()
import jax, jax.numpy as jnp
f = jax.jit(lambda x: jax.lax.fori_loop(0, 100, lambda i, v: jnp.sin(v) * 1.5, x))
text = f.lower(jnp.ones(4096)).compile().as_text()
print('xla_cpu_small_call="true"' in text, os.environ.get("XLA_FLAGS", ""))
"""


def _clean_env(**env):
    return {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", xla_loops.ENV)} | env


def _probe(call="configure", **env):
    out = subprocess.run(
        [sys.executable, "-c", PROBE, call], env=_clean_env(**env), capture_output=True, text=True, check=True
    )
    hoisted, _, flags = out.stdout.strip().partition(" ")
    return hoisted == "True", flags.split()


def test_importing_afmjax_sets_nothing():
    assert _probe("import-only", XLA_FLAGS="--xla_force_host_platform_device_count=2") == (
        False,
        ["--xla_force_host_platform_device_count=2"],
    )
    assert _probe("import-only") == (False, [])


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
def test_configure_compiles_loops_whole_unless_told_not_to(env, hoisted):
    got, flags = _probe(**env)
    assert got is hoisted
    assert all(o in flags for o in xla_loops.options()) is hoisted
    assert set(env.get("XLA_FLAGS", "").split()) <= set(flags)


@pytest.mark.skipif(not X86, reason="the options are set on x86-64 only")
def test_the_console_script_configures_before_it_runs():
    code = (
        "import os, afmjax.cli.app as app\n"
        "app.main = lambda argv=None, commands=None: print(os.environ.get('XLA_FLAGS', '')) or 0\n"
        "app.entry()"
    )
    out = subprocess.run([sys.executable, "-c", code], env=_clean_env(), capture_output=True, text=True, check=True)
    assert out.stdout.split() == xla_loops.options()


def test_options_only_on_x86_and_never_on_a_started_backend():
    assert xla_loops.options("aarch64") == []
    assert xla_loops.hoist_loops({}, machine="arm64") is False
    assert any("max_isa=AVX" in o for o in xla_loops.options("x86_64"))
    import jax.numpy as jnp

    jnp.zeros(1).block_until_ready()  # the backend is up in this process
    assert xla_loops.backend_started()
    env = {"XLA_FLAGS": "--xla_dump_to=/nowhere"}
    assert xla_loops.hoist_loops(env, machine="x86_64") is False
    assert env == {"XLA_FLAGS": "--xla_dump_to=/nowhere"}
    assert xla_loops.hoist_loops({"XLA_FLAGS": " ".join(xla_loops.options("x86_64"))}, machine="x86_64") is True
    assert xla_loops.in_effect({"XLA_FLAGS": " ".join(xla_loops.options())}) is bool(xla_loops.options())
    assert xla_loops.in_effect({"XLA_FLAGS": "--xla_cpu_max_isa=AVX"}) is False


@pytest.mark.skipif(not X86, reason="the options are set on x86-64 only")
@pytest.mark.parametrize("off", [False, True])
def test_configuring_after_the_backend_started_warns_unless_turned_off(off):
    code = "import jax.numpy as jnp; jnp.zeros(1).block_until_ready(); import afmjax; afmjax.configure_xla()"
    env = _clean_env(**({xla_loops.ENV: "off"} if off else {}))
    err = subprocess.run(
        [sys.executable, "-W", "always", "-c", code], env=env, capture_output=True, text=True, check=True
    ).stderr
    assert ("RuntimeWarning" in err and "call it before the first JAX computation" in err) is not off
