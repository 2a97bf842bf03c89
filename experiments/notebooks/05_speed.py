# %% [markdown]
# # Speed: one trajectory, a batched sweep and a gradient step against the SciPy solver
#
# The reference is the event-driven SciPy solver of the tests (`tests/reference.py`: DOP853
# between impacts, each impact located as an event and reversed with the restitution), run on
# `thesis-single` over a 6 nm flat at b = 45 nm from rest for 100 us (Figure 4.1's run). afmjax
# runs the same trajectory with its fixed-step exact mode at 1 ns, then many at once under
# `vmap`, then a reverse-mode gradient through a closed-loop run. Timings are the best of 3
# after compilation, on this machine, in this process: compare the ratios, not the seconds
# (`experiments/bench_simulate.py` and `bench_tuning.py` record them with machine and versions).

# %%
import os
import sys
import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import afmjax as aj
import tuning

# the SciPy reference solver of the test suite (a notebook runs in its own folder)
sys.path.insert(0, os.path.join(os.path.abspath(""), "..", "..", "tests"))
import reference as ref  # noqa: E402

aj.configure_xla()  # afmjax's XLA options, before the first JAX computation


def best_of(fn, repeat=3):
    fn()  # compile and warm up
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


p = aj.get_preset("thesis-single").params
surface = aj.flat(6e-9)
T_END = 100e-6
rows = []

# %% [markdown]
# ## One trajectory

# %%
c = ref.constants_from(p, 6e-9)
t_ref = best_of(lambda: ref.solve(c, T_END / 1e-6, rtol=1e-9, atol=1e-9), repeat=1)
hits_ref, _, _ = ref.solve(c, T_END / 1e-6, rtol=1e-9, atol=1e-9)
run = aj.make_run(
    p, dt=1e-9, periods=T_END * p.drive_frequency[0], window=1.0, impact="reset", records=1, max_impacts=256
)
one = jax.jit(lambda q: aj.simulate(q, surface, run))
t_one = best_of(lambda: jax.block_until_ready(one(p)))
res = one(p)
hits, _ = aj.impact_list(res, run)
k = min(8, len(hits), len(hits_ref))
err_us = np.max(np.abs(hits[:k] / 1e-6 - hits_ref[:k]))
steps = run.n_steps
rows.append(("SciPy event-driven (rtol 1e-9)", t_ref, 1))
rows.append(("afmjax exact, 1 ns steps", t_one, 1))
print(f"{len(hits_ref)} impacts (SciPy), {len(hits)} (afmjax); first {k} impact times agree to {err_us * 1e3:.2f} ns")
print(f"one trajectory: SciPy {t_ref:.3f} s, afmjax {t_one:.3f} s ({t_one / steps * 1e9:.0f} ns per step)")

# %% [markdown]
# ## A batch of trajectories (base heights 40-50 nm) in one call

# %%
batch_rows = []
for n in (16, 64, 256):
    ps = [aj.replace(p, base=b) for b in np.linspace(40e-9, 50e-9, n)]
    stacked = jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *ps)
    many = jax.jit(jax.vmap(lambda q: aj.simulate(q, surface, run).acc))
    t = best_of(lambda many=many, stacked=stacked: jax.block_until_ready(many(stacked)), repeat=2)
    batch_rows.append((n, t, t / (n * steps) * 1e9))
    rows.append((f"afmjax vmap over {n} trajectories", t, n))
for n, t, ns in batch_rows:
    print(f"batch {n:4d}: {t:.3f} s, {ns:.0f} ns per trajectory step, {n * t_ref / t:.0f}x SciPy's throughput")

# %% [markdown]
# ## A gradient step of the tuning objective
#
# Value and gradient of the smooth-mode ISE with respect to (log Kp, log Ki) through a 60-period
# closed-loop run over two surfaces (`tapping`, lock-in PI, 8 ns steps), against the forward
# value alone, and against the central differences that would replace it (4 forward runs).

# %%
problem = tuning.make_problem(surfaces=("flat", "square"), periods=60.0, warm_periods=200.0)
smooth = tuning.prepare(problem, mode="smooth")
names = ("kp", "ki")


def loss(lg):
    return tuning.objective(smooth, names, jnp.exp(lg))


lg = jnp.log(jnp.asarray([10.0, 5e4], dtype=jnp.float32))
forward = jax.jit(loss)
value_and_grad = jax.jit(jax.value_and_grad(loss))
t_f = best_of(lambda: jax.block_until_ready(forward(lg)))
t_g = best_of(lambda: jax.block_until_ready(value_and_grad(lg)))
rows.append(("objective, forward (2 surfaces, 60 periods)", t_f, 1))
rows.append(("objective, value and gradient", t_g, 1))
print(
    f"forward {t_f:.3f} s, value and gradient {t_g:.3f} s: {t_g / t_f:.1f}x the forward "
    f"(central differences in 2 gains: 4x)"
)

# %%
print(f"{'what':46} {'wall [s]':>9} {'runs':>5} {'s per run':>10}")
for name, t, n in rows:
    print(f"{name:46} {t:9.3f} {n:5d} {t / n:10.4f}")
fig, ax = plt.subplots(figsize=(7, 3.5))
ax.barh([r[0] for r in rows][::-1], [r[1] / r[2] for r in rows][::-1], color="tab:blue")
ax.set_xscale("log")
ax.set_xlabel("wall seconds per run (best of repeats)")
fig.tight_layout()
plt.show()
