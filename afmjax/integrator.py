"""One fixed step of the semi-implicit (symplectic) Euler scheme, as a pure function.

State vector ``y`` (one array, so reverse-mode scans stay cheap on CPU; jax issue 40150):

    y = [z (N), v (N), Kahan compensations of z and v (2N), cos th (K), sin th (K),
         compensations of cos th and sin th (2K), sigma, sigma_rate]

z_i are modal deflections [nm], v_i the modal velocities [nm/us] at the half step before the
current time (kick-drift form: v_{n+1/2} = v_{n-1/2} + dt a(z_n), z_{n+1} = z_n + dt v_{n+1/2};
the positions are those of Stormer-Verlet, second order). Damping uses the mean of the old and
new velocity, solved in closed form. The drive phase th_k = w_k t + psi_k is a phasor rotated by
a fixed angle each step and renormalised, which removes per-step sin/cos. Sums that add a small
increment to a large value every step carry a Kahan compensation: in float32 a 1 ns step adds
~1e-4 of z, and uncompensated rounding stops the impact times converging below ~1 ns.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import surfaces as surf
from .contact import penalty_force
from .forces import contact_damping, interaction_force
from .kahan import kahan_add
from .loop import loop_step
from .model import Model, free_response

__all__ = [
    "Layout",
    "base_height",
    "impact_record",
    "initial_state",
    "interaction",
    "project_onto_surface",
    "sample_ahead",
    "step",
    "step_ahead",
    "tip_distance",
]


class Layout(NamedTuple):
    """Slices of the packed state vector for N modes, K tones and ``n_loop`` feedback-loop slots
    (0 for a fixed base; see `afmjax.loop`)."""

    n_modes: int
    n_tones: int
    n_loop: int = 0

    @property
    def z(self):
        return slice(0, self.n_modes)

    @property
    def v(self):
        return slice(self.n_modes, 2 * self.n_modes)

    @property
    def comp(self):  # compensation of (z, v)
        return slice(2 * self.n_modes, 4 * self.n_modes)

    @property
    def cos(self):
        o = 4 * self.n_modes
        return slice(o, o + self.n_tones)

    @property
    def sin(self):
        o = 4 * self.n_modes + self.n_tones
        return slice(o, o + self.n_tones)

    @property
    def phasor_comp(self):  # compensation of (cos, sin)
        o = 4 * self.n_modes + 2 * self.n_tones
        return slice(o, o + 2 * self.n_tones)

    @property
    def sigma(self):
        return 4 * self.n_modes + 4 * self.n_tones

    @property
    def sigma_rate(self):
        return self.sigma + 1

    @property
    def loop(self):  # [b, int e, int int e, filtered A, estimator state...]
        return slice(self.sigma + 2, self.sigma + 2 + self.n_loop)

    @property
    def size(self):
        return self.sigma + 2 + self.n_loop


def base_height(model: Model, y, layout: Layout):
    """The base height b in state ``y``: the loop's output, or the fixed ``model.base``."""
    return y[layout.loop.start] if layout.n_loop else model.base


def tip_distance(b, z_tip, sigma):
    return b + z_tip - sigma


def initial_state(model: Model, surface, layout: Layout, start: str, key=None):
    """State at t = 0: 'rest' (all modes at zero deflection and velocity), 'free' (the
    steady linear free oscillation, velocities taken at t = -dt/2 as the scheme stores them) or
    'thermal' ('free' plus each mode's thermal equilibrium draw from ``key``: z_i ~ N(0, k_B T /
    k_i), v_i ~ N(0, k_B T / m_i), the stationary state of the linear free cantilever)."""
    dtype = model.dt.dtype
    if start == "rest":
        z = jnp.zeros(layout.n_modes, dtype)
        v = jnp.zeros(layout.n_modes, dtype)
    elif start in ("free", "thermal"):
        z, _ = free_response(model, jnp.zeros((), dtype))
        _, v = free_response(model, -0.5 * model.dt)
        if start == "thermal":
            draw = jax.random.normal(key, (2, layout.n_modes), dtype)
            z = z + draw[0] * jnp.sqrt(model.kT * model.invm / model.w2)
            v = v + draw[1] * jnp.sqrt(model.kT * model.invm)
    else:
        raise ValueError(f"unknown start {start!r}")
    ph = model.drive_phase
    sigma0, rate0 = _sample(surface, jnp.zeros((), dtype))
    zeros = jnp.zeros(2 * (layout.n_modes + layout.n_tones), dtype)
    parts = [z, v, zeros[: 2 * layout.n_modes], jnp.cos(ph), jnp.sin(ph), zeros[2 * layout.n_modes :]]
    return jnp.concatenate(parts + [jnp.stack([sigma0, rate0])]).astype(dtype)


def _hertz_here(model: Model, surface, x):
    if not surface.has_material:
        return model.hertz
    E_s = surf.modulus(surface, x)
    E_star = 1.0 / (model.tip_compliance + model.sample_poisson / E_s)
    return (4.0 / 3.0) * E_star * model.sqrt_R


class _State(NamedTuple):
    """The packed state as Python lists of scalars (N and K are small and static).

    The step is written on scalars, like a hand-written loop: with every intermediate of one
    shape, XLA fuses the whole step into one kernel (and, under vmap, into one kernel over the
    batch); mixing (N,)-vectors with scalars splits it into many, which on CPU costs ~20x.
    """

    z: list
    v: list
    cz: list
    cv: list
    c: list
    s: list
    cc: list
    cs: list
    sigma: jnp.ndarray
    rate: jnp.ndarray
    b: jnp.ndarray  # base height during the step
    loop: list | None  # feedback-loop slots, None for a fixed base


def _unpack(y, layout: Layout, model: Model) -> _State:
    items = lambda sl: [y[i] for i in range(sl.start, sl.stop)]  # noqa: E731
    N, K = layout.n_modes, layout.n_tones
    comp, pcomp = items(layout.comp), items(layout.phasor_comp)
    return _State(
        items(layout.z),
        items(layout.v),
        comp[:N],
        comp[N:],
        items(layout.cos),
        items(layout.sin),
        pcomp[:K],
        pcomp[K:],
        y[layout.sigma],
        y[layout.sigma_rate],
        base_height(model, y, layout),
        items(layout.loop) if layout.n_loop else None,
    )


def _pack(st: _State, *, slots: bool = False):
    items = (*st.z, *st.v, *st.cz, *st.cv, *st.c, *st.s, *st.cc, *st.cs, st.sigma, st.rate, *(st.loop or []))
    return tuple(items) if slots else jnp.stack(items)


def _forces(model: Model, surface, st: _State, n, *, mode: str, impact: str, force_model: str):
    t = n.astype(model.dt.dtype) * model.dt
    l = tip_distance(st.b, sum(st.z), st.sigma)
    hertz = _hertz_here(model, surface, surf.position(surface, t))
    force = interaction_force(l, hr6=model.hr6, a0=model.a0, hertz=hertz, model=force_model)
    if impact == "reset" and mode == "smooth":
        force = force + penalty_force(l, sum(st.v) - st.rate, model.k_c, model.c_c)
    drive = sum(model.drive_force[k] * st.s[k] for k in range(len(st.s)))
    return force, drive, l


def interaction(model: Model, surface, y, n, *, layout: Layout, mode: str, impact: str, force_model: str):
    """Tip-sample force (with the smooth penalty where it applies), drive force and distance
    at t_n for state ``y``: (force [nN], drive [nN], l [nm]). Shared by the step and the
    observables, so both see the same force."""
    return _forces(model, surface, _unpack(y, layout, model), n, mode=mode, impact=impact, force_model=force_model)


def _advance(
    model: Model,
    surface,
    st: _State,
    n,
    *,
    mode: str,
    impact: str,
    force_model: str,
    ahead=None,
    noise=None,
    detector=None,
    viscous: bool = False,
):
    """The step without the impact law: (new state, kick accelerations, l_n, the sample's mean
    rate over the step). ``ahead``: the sample (height, rate) at t_{n+1} if already known;
    ``noise``: the step's N standard normal draws for the thermal forces, or None; ``detector``:
    the step's two detector draws (deflection, its phase-shifted copy) or None; ``viscous``
    (static): include the viscous contact force (without it the step is the elastic one, op for op)."""
    dt = model.dt
    t = n.astype(dt.dtype) * dt
    force, drive, l = _forces(model, surface, st, n, mode=mode, impact=impact, force_model=force_model)
    # Q-control on the measured deflection, phase-shifted to the delayed tip velocity at the drive
    # (see Params): velocity term cos(w_d tau) z', deflection term w_d sin(w_d tau) z
    f_tip = drive + force - model.q_control * sum(st.v) - model.q_control_z * sum(st.z)
    if detector is not None:
        # the detector's noise goes round the Q-control loop too: on the deflection, and on the
        # phase shifter's output (white noise through an all-pass stays white of the same
        # density; taken as an independent draw, uncorrelated at equal times like a Hilbert pair)
        quad, read = detector[1] * model.drive_omega[0], detector[0]
        f_tip = f_tip - model.detector_std * (model.q_control * quad + model.q_control_z * read)
    N = len(st.z)
    kicks = []  # accelerations without the viscous contact force, damping at the mid step
    for i in range(N):
        f_i = f_tip if noise is None else f_tip + model.thermal_force[i] * noise[i]
        kicks.append((-model.w2[i] * st.z[i] + f_i * model.invm[i] - model.g[i] * st.v[i]) * model.kick_den[i])
    if viscous:
        # the viscous contact force -c (dl/dt) at the mid-step approach speed, as the damping:
        # implicit, solved in closed form (it couples the modes through the tip's speed, a
        # rank-one system)
        c_visc = contact_damping(l, a0=model.a0, visc=model.visc, model=force_model)
        u_mid = (sum(st.v) - st.rate + 0.5 * dt * sum(kicks)) / (1.0 + 0.5 * dt * c_visc * model.visc_share)
        f_visc = c_visc * u_mid
        kicks = [kicks[i] - f_visc * model.invm[i] * model.kick_den[i] for i in range(N)]
    z, v, cz, cv, acc = [], [], [], [], []
    for i in range(N):
        # kick then drift
        a = kicks[i]
        vi, cvi = kahan_add(st.v[i], dt * a, st.cv[i])
        zi, czi = kahan_add(st.z[i], dt * (st.v[i] + dt * a), st.cz[i])
        z.append(zi), v.append(vi), cz.append(czi), cv.append(cvi), acc.append(a)
    c, s, cc, cs = [], [], [], []
    for k in range(len(st.c)):
        # drive phasor: rotate by w dt, then a first-order renormalisation
        ck, cck = kahan_add(st.c[k], -(st.c[k] * model.rot_omc[k] + st.s[k] * model.rot_sin[k]), st.cc[k])
        sk, csk = kahan_add(st.s[k], -(st.s[k] * model.rot_omc[k] - st.c[k] * model.rot_sin[k]), st.cs[k])
        norm = 1.5 - 0.5 * (ck * ck + sk * sk)
        c.append(ck * norm), s.append(sk * norm), cc.append(cck), cs.append(csk)
    sigma, rate = _sample(surface, t + dt) if ahead is None else ahead
    # the sample's mean velocity over the step, analytic: a difference of heights would lose
    # ~3e-4 of the approach speed to float32 cancellation at 1 ns steps
    rate_mid = 0.5 * (st.rate + rate)
    return _State(z, v, cz, cv, c, s, cc, cs, sigma, rate, st.b, st.loop), acc, l, rate_mid


def step(
    model: Model,
    surface,
    y,
    n,
    *,
    layout: Layout,
    mode: str,
    impact: str,
    force_model: str,
    loop=None,
    noise=None,
    viscous: bool = False,
):
    """Advance ``y`` from t_n = n dt to t_{n+1}; returns the new packed state.

    ``mode``: 'exact' (reset law with located crossing) or 'smooth' (penalty contact);
    ``impact``: 'reset' (the mode's impact law) or 'none' (interaction forces only). The step's
    impact record is not returned: any output derived from the impact test next to the state
    splits the loop body into many kernels (~15x slower on CPU); `impact_record` recomputes it.
    ``loop``: None (fixed base) or (`LoopSpec`, `LoopConsts`): the feedback loop reads the
    deflection at t_n and sets the base for the next step (one sample of delay, as a digital
    controller's conversion). Reading the step's input, not its result, keeps the loop's update
    and the cantilever's in separate small kernels: fused with the end-of-step deflection, XLA
    recomputes the whole step inside each loop slot's kernel (~10x slower).
    ``noise``: None, or (thermal, detector), each None or the step's standard normal draws: mode i's
    thermal force is ``model.thermal_force[i]`` times thermal[i], the noise on the deflection the loop
    reads ``model.detector_std`` times detector[0], on Q-control's phase-shifted copy of it the
    same times detector[1]. ``viscous`` (static): the Kelvin-Voigt
    contact's viscous force is compiled in (`Run.viscous`).
    """
    return step_ahead(
        model,
        surface,
        y,
        n,
        None,
        layout=layout,
        mode=mode,
        impact=impact,
        force_model=force_model,
        loop=loop,
        noise=noise,
        viscous=viscous,
    )[0]


def sample_ahead(surface, n, dt):
    """The sample (height, rate) at t_{n+1}, as `step_ahead` carries it (the same rounding as the
    step's own)."""
    return _sample(surface, n.astype(dt.dtype) * dt + dt)


def step_ahead(
    model: Model,
    surface,
    y,
    n,
    ahead,
    *,
    layout: Layout,
    mode: str,
    impact: str,
    force_model: str,
    loop=None,
    record: bool = False,
    noise=None,
    viscous: bool = False,
    feedforward=None,
):
    """`step` with the sample at t_{n+1} passed in (``ahead``, from `sample_ahead`; None: computed
    here) and the sample at t_{n+2} returned: (new state, next ``ahead``[, impact record]).

    Why: XLA's CPU fusion copies a cheap producer into every consumer kernel, and the sample
    height (a table look-up for a profile) feeds every slot of the state through the impact law:
    batched, the look-up ran ~6 times per step. Carried one step ahead in the scan, it is
    computed once, into the carry (`afmjax.simulate` computes a record's samples at once,
    vectorised, and passes each step its own). ``record``: also return the step's impact record
    (`impact_record`), for scans that observe inside the step. ``y``: the packed state vector,
    or its slots as a tuple of scalars (``tuple(y)``), returned as a tuple too: a scan that
    carries the tuple keeps each slot in a buffer of its own, so that under vmap every slot is one
    contiguous vector over the batch (measured 2-3x faster batched than the packed (batch, slots)
    matrix, whose slots are strided columns and whose repacking is a kernel of its own).
    ``feedforward``: the loop's feedforward value this step [nm] (`afmjax.loop.feedforward_at`;
    None: the loop reads its profile itself)."""
    st0 = _unpack(y, layout, model)
    thermal, detector = _noise_parts(noise, layout)
    st, acc, l, rate_mid = _advance(
        model,
        surface,
        st0,
        n,
        mode=mode,
        impact=impact,
        force_model=force_model,
        ahead=ahead,
        noise=thermal,
        detector=detector,
        viscous=viscous,
    )
    rec = None
    if impact == "reset" and mode == "exact":
        z, v, (hit, theta, speed) = _reset(model, l, st.z, st.v, acc, rate_mid, st.sigma, st.b)
        dv = jnp.stack([va - vb for va, vb in zip(v, st.v, strict=True)])
        rec = (hit, theta, speed, dv)
        st = st._replace(z=z, v=v)
    elif record:
        zero = jnp.zeros((), model.dt.dtype)
        rec = (zero, zero, zero, jnp.zeros(layout.n_modes, model.dt.dtype))
    if loop is not None:
        spec, consts = loop
        read = sum(st0.z) if detector is None else sum(st0.z) + model.detector_std * detector[0]
        new = loop_step(spec, consts, st0.loop, n, read, st0.sigma, st0.c[0], st0.s[0], model.dt, feedforward)
        st = st._replace(loop=new)
    out = (_pack(st, slots=isinstance(y, tuple)), sample_ahead(surface, n + 1, model.dt))
    return out + (rec,) if record else out


def impact_record(
    model: Model,
    surface,
    y,
    n,
    *,
    layout: Layout,
    mode: str,
    impact: str,
    force_model: str,
    noise=None,
    viscous: bool = False,
):
    """The impact law's record of the step from ``y`` at t_n, recomputed with the step's own
    code (and its ``noise``, see `step`): (hit, theta, speed, dv) -- 1 if a non-resting impact
    happened, its crossing time as a fraction of the step, its approach speed [nm/us], and the
    velocity change (N,) that the impulses (impact and projection) gave each mode. Zeros without
    the exact reset."""
    zero = jnp.zeros((), model.dt.dtype)
    if not (impact == "reset" and mode == "exact"):
        return zero, zero, zero, jnp.zeros(layout.n_modes, model.dt.dtype)
    st, acc, l, rate_mid = _advance(
        model,
        surface,
        _unpack(y, layout, model),
        n,
        mode=mode,
        impact=impact,
        force_model=force_model,
        noise=_noise_parts(noise, layout)[0],
        detector=_noise_parts(noise, layout)[1],
        viscous=viscous,
    )
    _, v_after, (hit, theta, speed) = _reset(model, l, st.z, st.v, acc, rate_mid, st.sigma, st.b)
    return hit, theta, speed, jnp.stack([va - vb for va, vb in zip(v_after, st.v, strict=True)])


def _noise_parts(noise, layout: Layout):
    """(thermal draws as a list of N scalars or None, detector draw or None) of a step's ``noise``."""
    if noise is None:
        return None, None
    thermal, detector = noise
    if thermal is not None:
        thermal = [thermal[i] for i in range(layout.n_modes)]
    return thermal, detector


def project_onto_surface(model: Model, y, layout: Layout):
    """Move a tip that starts inside the sample onto its surface (mass-weighted, as `_reset`)."""
    z = y[layout.z]
    l = tip_distance(base_height(model, y, layout), jnp.sum(z), y[layout.sigma])
    shift = jnp.where(l < 0, -l, 0.0) * model.invm * model.m_eff
    return y.at[layout.z].add(shift)


def _sample(surface, t):
    """Sample height under the tip at time ``t`` and its rate of change."""
    h, slope = surf.height_and_slope(surface, surf.position(surface, t))
    return h, slope * surface.scan_speed


def _reset(model: Model, l, z_new, v_new, acc, sigma_rate, sigma_new, b):
    """Exact impact law inside the step (see `afmjax.contact`) and projection onto the surface.

    Works on lists of modal scalars; returns (z, v, (hit, theta, speed))."""
    dt = model.dt
    N = len(z_new)
    l_new = tip_distance(b, sum(z_new), sigma_new)
    cross = (l >= 0) & (l_new < 0)
    gap = jnp.where(cross, l - l_new, 1.0)
    theta = jnp.where(cross, l / gap, 0.0)
    a_tip = sum(acc)
    u_c = sum(v_new) - sigma_rate + a_tip * (theta - 0.5) * dt  # relative velocity at the crossing
    speed = jnp.maximum(-u_c, 0.0)
    resting = 2.0 * model.restitution * speed < jnp.maximum(-a_tip, 0.0) * dt
    r_eff = jnp.where(resting, 0.0, model.restitution)
    J = jnp.where(cross, (1.0 + r_eff) * speed * model.m_eff, 0.0)
    share = [model.invm[i] * model.m_eff for i in range(N)]
    v_new = [v_new[i] + J * model.invm[i] for i in range(N)]
    z_new = [z_new[i] + (1.0 - theta) * dt * J * model.invm[i] for i in range(N)]

    # still inside (surface rising faster than the tip, or resting): carry the tip on the surface
    l_end = tip_distance(b, sum(z_new), sigma_new)
    lift = jnp.where(l_end < 0, -l_end, 0.0)
    z_new = [z_new[i] + lift * share[i] for i in range(N)]
    rel = sum(v_new) - sigma_rate
    stop = jnp.where((l_end < 0) & (rel < 0), -rel, 0.0)
    v_new = [v_new[i] + stop * share[i] for i in range(N)]

    hit = (cross & ~resting).astype(dt.dtype)
    return z_new, v_new, (hit, theta, speed)
