"""vmap over parameters and surfaces gives what the single runs give."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import afmjax as aj


def test_vmap_over_base_heights_matches_single_runs():
    p = aj.get_preset("thesis-single").params
    run = aj.make_run(p, dt=1e-9, periods=3, window=2)
    bases = jnp.array([40e-9, 45e-9, 60e-9, 1e-6])

    def lockin(b):
        q = dataclasses.replace(p, base=b)
        res = aj.simulate(q, aj.flat(6e-9), run)
        return aj.tone_lockin(res, q)[0][0], res.counters[1]

    batched, hits = jax.jit(jax.vmap(lockin))(bases)
    for i, b in enumerate(bases):
        single, n_hits = lockin(b)
        np.testing.assert_allclose(float(batched[i]), float(single), rtol=1e-5)
        assert int(hits[i]) == int(n_hits)
    assert int(hits[0]) > int(hits[-1]) == 0  # closer bases hit the sample, the far one never


def test_vmap_over_surface_heights_matches_single_runs():
    p = dataclasses.replace(aj.get_preset("tapping").params, base=48e-9)
    run = aj.make_run(p, dt=1e-9, periods=5, window=3, start="free")
    heights = jnp.array([0.0, 2e-9, 4e-9])

    def amplitude(h):
        surf = dataclasses.replace(aj.flat(0.0), p=jnp.zeros(5).at[0].set(h))
        return aj.half_peak_to_peak(aj.simulate(p, surf, run), p)

    out = np.asarray(jax.vmap(amplitude)(heights))
    single = np.array([float(amplitude(h)) for h in heights])
    np.testing.assert_allclose(out, single, rtol=1e-5)
    assert out[0] > out[1] > out[2]  # a higher sample squeezes the oscillation
