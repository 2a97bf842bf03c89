"""The console script's persistent compilation cache: where it goes, and that programs land there."""

import os
import subprocess
import sys

from afmjax.cache import compile_cache_dir


def test_the_cache_folder_follows_the_environment():
    assert compile_cache_dir({}).endswith(os.path.join(".cache", "afmjax", "jax"))
    assert compile_cache_dir({"XDG_CACHE_HOME": "/x"}) == os.path.join("/x", "afmjax", "jax")
    assert compile_cache_dir({"AFMJAX_COMPILE_CACHE": "/c", "XDG_CACHE_HOME": "/x"}) == "/c"
    for off in ("off", "0", "", "OFF"):
        assert compile_cache_dir({"AFMJAX_COMPILE_CACHE": off}) is None
    # a cache the user set for JAX itself is JAX's to use: nothing is changed
    assert compile_cache_dir({"JAX_COMPILATION_CACHE_DIR": "/j", "AFMJAX_COMPILE_CACHE": "/c"}) is None


_COMPILE = """
import afmjax as aj, jax, jax.numpy as jnp
assert aj.cache.use_compile_cache() is not None
print(float(jax.jit(lambda x: jnp.sin(x) * 3.0)(jnp.float32(0.5))))
"""


def test_a_compiled_program_is_kept_in_the_folder(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["AFMJAX_COMPILE_CACHE"] = str(tmp_path / "cache")
    out = subprocess.run([sys.executable, "-c", _COMPILE], env=env, check=True, capture_output=True, text=True)
    assert abs(float(out.stdout.split()[-1]) - 3.0 * 0.479425538604203) < 1e-6
    assert os.listdir(tmp_path / "cache")  # the program was written
    again = subprocess.run([sys.executable, "-c", _COMPILE], env=env, check=True, capture_output=True, text=True)
    assert again.stdout == out.stdout  # loaded, the same program gives the same number


_COUNT = """
import afmjax as aj, jax, jax.numpy as jnp
aj.cache.use_compile_cache()
with aj.compiles.counting() as c:
    f = jax.jit(lambda x: jnp.cos(x) * 7.0 + 1.0)
    f(jnp.float32(0.25)); f(jnp.float32(0.5))  # one shape: one program
print(c.compiles, c.cache_hits, c.programs_compiled)
"""


def test_compiles_are_counted_and_the_second_run_compiles_nothing(tmp_path):
    # the first process compiles the program (a cache miss); a second process with the same
    # cache loads it: counted as a compile that the cache served, no program compiled
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["AFMJAX_COMPILE_CACHE"] = str(tmp_path / "cache")
    runs = [
        subprocess.run([sys.executable, "-c", _COUNT], env=env, check=True, capture_output=True, text=True)
        for _ in range(2)
    ]
    first, second = ([int(v) for v in r.stdout.split()[-3:]] for r in runs)
    assert first[0] >= 1 and first[1] == 0 and first[2] == first[0]
    assert second[0] == first[0] and second[1] == second[0] and second[2] == 0
