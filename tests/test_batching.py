"""vmap over parameters and surfaces gives what the single runs give."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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


def test_batched_like_keeps_values_and_batches_where_the_reference_is():
    value = (jnp.zeros(3), jnp.array(2.5), jnp.array([1, -1], jnp.int32))
    refs = jnp.array([[1.0, np.nan], [np.inf, 0.0]])  # a non-finite reference changes nothing
    out = jax.vmap(lambda r: aj.batching.batched_like(value, r))(refs)
    for got, want in zip(out, value, strict=True):
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, np.broadcast_to(want, (2, *want.shape)))
    # batched under vmap: a value vmap must not return unbatched; unbatched outside any vmap
    with pytest.raises(ValueError):
        jax.vmap(lambda r: aj.batching.batched_like(value, r), out_axes=None)(refs)
    jax.vmap(lambda r: value, out_axes=None)(refs)
    for got, want in zip(aj.batching.batched_like(value, refs[0]), value, strict=True):
        assert got.shape == want.shape and got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)


def _carry_changes(f, *args):
    """(changed, scans): of the scans holding scans of their own, how many had carries that vmap
    had to batch beyond their start while tracing ``f`` (each one: its body, and every scan inside
    it, batched once more; a lone scan, such as a binary search's, costs one small body more).
    None where this JAX's scan batching rule is not where it was (0.10)."""
    try:
        from jax._src.interpreters import batching
        from jax._src.lax.control_flow import loops
    except ImportError:
        return None
    table = batching.fancy_primitive_batchers if loops.scan_p in batching.fancy_primitive_batchers else None
    table = batching.primitive_batchers if table is None else table
    rule = table.get(loops.scan_p)
    if rule is not loops._scan_batching_rule:
        return None
    changes = []

    def counting(axis_data, args, dims, reverse, length, jaxpr, num_consts, num_carry, unroll):
        start = [d is not None for d in dims[num_consts : num_consts + num_carry]]
        outs, out_dims = rule(axis_data, args, dims, reverse, length, jaxpr, num_consts, num_carry, unroll)
        if any(e.primitive is loops.scan_p for e in jaxpr.jaxpr.eqns):
            changes.append([d is not None for d in out_dims[:num_carry]] != start)
        return outs, out_dims

    table[loops.scan_p] = counting
    try:
        jax.make_jaxpr(f)(*args)
    finally:
        table[loops.scan_p] = rule
    return sum(changes), len(changes)


def test_vmapped_raster_batches_every_scan_in_one_pass():
    # the closed-loop raster nests five scans; a carry starting unbatched doubled the tracing at
    # every level (the default tune's objective: 68 scan batchings, 25 after)
    p = aj.get_preset("tapping").params
    control, spec = aj.loop.make_control("pi", kp=0.5, ki=3e4, setpoint=0.9, feedforward=True, ff_gain=0.5)
    run = aj.make_run(p, dt=8e-9, periods=6, window=6, loop=spec, records=6, observe="loop", noise=("thermal",))
    x = np.linspace(0.0, 60e-9, 61)
    line = aj.profile(x, np.where(x > 30e-9, 2e-9, 0.0), scan_speed=1e-3)
    lines = jax.tree.map(lambda a: np.stack([a, a]), line)
    engaged = aj.engage(p, control, spec, dt=8e-9, height=0.0, periods=20)
    start = jnp.broadcast_to(engaged, (3, engaged.shape[0]))
    keys = jax.random.split(jax.random.key(0), 3)
    f = jax.vmap(lambda y0, k: aj.raster(p, lines, run, y0, control, key=k).acc)
    counted = _carry_changes(f, start, keys)
    if counted is None:
        pytest.skip("this JAX's scan batching rule is elsewhere")
    changed, scans = counted
    assert scans >= 3 and changed == 0
