"""Window reductions: the running sums and extrema a run keeps over its observation window.

`Acc` is their layout (names to positions in the packed vectors) and `Window` the same values
by name (`Acc.unpack`, `Result.window`): what readers of a result use; `step_terms` gives one step's
contribution, `loop_terms` the closed loop's, `weights` the window masks and lock-in tapers that
multiply them. The full observation computes these vectorised over a chunk's emitted states;
the loop-only observation carries `loop_terms` through the step loop itself.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import jax.numpy as jnp
import numpy as np

from .forces import contact_damping
from .integrator import Layout, interaction
from .loop import measured_amplitude
from .model import Model

if TYPE_CHECKING:
    from .run import Run

__all__ = [
    "Acc",
    "Window",
    "LoopSums",
    "step_terms",
    "loop_terms",
    "sample_work",
    "weights",
    "tone_taper",
    "record_taper",
    "record_harmonics",
    "record_scale",
    "BIG",
]

BIG = 1e30  # the start of a running maximum


class Acc(NamedTuple):
    """Layout of the running reductions for N modes and K tones.

    Two vectors travel in the carry: ``sums`` (window sums, `SUMS` then the per-mode and per-tone
    `BLOCKS`) and ``extrema`` (running maxima of `EXTREMA`; minima are stored negated). Each is
    updated by one vector expression per step: many small scalar updates stop XLA's CPU backend
    from compiling the step loop into a single kernel and cost ~50x in speed.
    """

    n_modes: int
    n_tones: int
    controlled: bool = False
    SUMS = (
        "count",
        "sum_z",
        "impacts",
        "sum_speed",
        "dissipated",
        "virial",
        "drive_work",
        "damping_loss",
        "viscous",
        "sample_loss",
        "energy_start",
        "energy_end",
    )
    # "viscous": the energy the viscous contact dissipated, sum of c (dl/dt)^2 dt at the mid step.
    # "sample_loss": the energy the sample takes, in its own frame (`sample_work`)
    # Per mode: eq. 2.5's transfer, the lock-in sums at the mode's own tone, the drive's work, the
    # damping loss and the stored energy's change over the window (each mode's energy balance), the
    # sum of z_i^2 (a thermal run's variance)
    BLOCKS = (
        "transfer",
        "mode_sin",
        "mode_cos",
        "mode_drive",
        "mode_damping",
        "mode_energy",
        "mode_sq",
        "tone_count",
        "tone_sin",
        "tone_cos",
        "loop",
    )
    EXTREMA = ("max_z", "neg_min_z", "neg_min_l", "max_force")
    # closed-loop metrics in the "loop" block: ISE, IAE, ITAE of e = A_r - A, sums of the
    # topography error (b - A_r - sigma) squared and plain, steps with the probe lost
    LOOP = ("ise", "iae", "itae", "topo_sq", "topo_sum", "probe_lost")

    def _sizes(self):
        sizes = {"tone": self.n_tones, "loop": len(self.LOOP) if self.controlled else 0}
        return [sizes.get(key.split("_")[0], self.n_modes) for key in self.BLOCKS]

    @property
    def n_sums(self):
        return len(self.SUMS) + sum(self._sizes())

    def index(self, name):
        """Position of a scalar in the packed vector (sums first, then extrema)."""
        if name in self.SUMS:
            return self.SUMS.index(name)
        return self.n_sums + self.EXTREMA.index(name)

    def block(self, name):
        o = len(self.SUMS)
        for key, size in zip(self.BLOCKS, self._sizes(), strict=True):
            if key == name:
                return slice(o, o + size)
            o += size
        raise KeyError(name)

    def own_tones(self):
        """Mode i is read at tone i (tone k is calibrated on mode k); modes beyond K at the last."""
        return np.minimum(np.arange(self.n_modes), self.n_tones - 1)

    @classmethod
    def of(cls, acc, n_modes: int, n_tones: int) -> Acc:
        """The layout of a packed vector ``acc`` of a run with ``n_modes`` and ``n_tones``:
        closed-loop when it holds the loop block."""
        plain = cls(n_modes, n_tones)
        return plain if acc.shape[-1] == plain.n_sums + len(cls.EXTREMA) else cls(n_modes, n_tones, True)

    def unpack(self, acc) -> Window:
        """The packed reductions ``acc`` (a leading batch axis is kept) as a `Window` by name;
        the minima come back with their sign (``min_z``, ``min_l``)."""
        scalars = {name: acc[..., self.index(name)] for name in self.SUMS}
        blocks = {name: acc[..., self.block(name)] for name in self.BLOCKS if name != "loop"}
        loop = None
        if self.controlled:
            block = acc[..., self.block("loop")]
            loop = LoopSums(*(block[..., i] for i in range(len(self.LOOP))))
        return Window(
            **scalars,
            **blocks,
            loop=loop,
            max_z=acc[..., self.index("max_z")],
            min_z=-acc[..., self.index("neg_min_z")],
            min_l=-acc[..., self.index("neg_min_l")],
            max_force=acc[..., self.index("max_force")],
        )

    def init(self, dtype):
        return jnp.zeros(self.n_sums, dtype), jnp.full(len(self.EXTREMA), -BIG, dtype)

    def pack(self, acc):
        return jnp.concatenate(acc)


class LoopSums(NamedTuple):
    """The closed loop's window sums (internal units: nm, us): ``ise``, ``iae``, ``itae`` of the
    amplitude error e = A_r - A (nm^2 us, nm us, nm us^2); ``topo_sq`` and ``topo_sum`` of the
    topography error b - A_r - sigma per step (nm^2, nm); ``probe_lost``: steps with the probe lost."""

    ise: jnp.ndarray
    iae: jnp.ndarray
    itae: jnp.ndarray
    topo_sq: jnp.ndarray
    topo_sum: jnp.ndarray
    probe_lost: jnp.ndarray


class Window(NamedTuple):
    """A run's window reductions by name (internal units: nm, us, nN, aJ), from `Acc.unpack`.

    Scalars (sums over the window's steps): ``count`` steps, ``sum_z`` deflection, ``impacts``,
    ``sum_speed`` of the impacts' approach speeds, ``dissipated`` energy taken from the tip by the
    sample, ``virial`` (sum of F z dt), ``drive_work``, ``damping_loss``, ``viscous`` (the
    viscous contact's dissipation), ``sample_loss`` (the energy the sample takes, in its own
    frame, `sample_work`), ``energy_start`` / ``energy_end`` (stored energy at the
    window's ends). Per mode (N,): ``transfer`` (eq. 2.5), ``mode_sin`` / ``mode_cos`` (lock-in
    sums at the mode's own tone), ``mode_drive``, ``mode_damping``, ``mode_energy`` (change
    over the window), ``mode_sq`` (sum of z_i^2). Per tone (K,): ``tone_count``, ``tone_sin``,
    ``tone_cos`` (tapered lock-in sums of the deflection). ``loop``: `LoopSums` for a
    closed-loop run, else None. Extrema: ``max_z``, ``min_z``, ``min_l`` (tip-sample distance),
    ``max_force``. With ``observe='loop'`` only ``count``, ``impacts``, ``sum_speed``,
    ``sample_loss``, ``loop`` and ``max_force`` are computed; the rest are NaN."""

    count: jnp.ndarray
    sum_z: jnp.ndarray
    impacts: jnp.ndarray
    sum_speed: jnp.ndarray
    dissipated: jnp.ndarray
    virial: jnp.ndarray
    drive_work: jnp.ndarray
    damping_loss: jnp.ndarray
    viscous: jnp.ndarray
    sample_loss: jnp.ndarray
    energy_start: jnp.ndarray
    energy_end: jnp.ndarray
    transfer: jnp.ndarray
    mode_sin: jnp.ndarray
    mode_cos: jnp.ndarray
    mode_drive: jnp.ndarray
    mode_damping: jnp.ndarray
    mode_energy: jnp.ndarray
    mode_sq: jnp.ndarray
    tone_count: jnp.ndarray
    tone_sin: jnp.ndarray
    tone_cos: jnp.ndarray
    loop: LoopSums | None
    max_z: jnp.ndarray
    min_z: jnp.ndarray
    min_l: jnp.ndarray
    max_force: jnp.ndarray


def step_terms(
    model: Model, surface, y0, y1, record, n, run: Run, layout: Layout, force_model: str, A: Acc, consts=None
):
    """Observables of the step from state ``y0`` (time t_n) to ``y1`` with impact ``record``
    (`impact_record`): the sum terms (unweighted, order of `Acc.SUMS` and `Acc.BLOCKS`) and the
    extrema."""
    dt = model.dt
    force, drive, l = interaction(
        model, surface, y0, n, layout=layout, mode=run.mode, impact=run.impact, force_model=force_model
    )
    z = y0[layout.z]
    z_tip = jnp.sum(z)
    hit, theta, speed, dv = record
    mode_work, v_mid, c_visc, u_mid, loss = sample_work(
        model, layout, y0, y1, record, force, l, run.viscous, force_model
    )
    mode_work = jnp.stack(mode_work)
    v_mid = jnp.stack(v_mid)
    mode_energy = 0.5 * model.m * (v_mid**2 + model.w2 * z**2)
    energy = jnp.sum(mode_energy)
    own = A.own_tones()
    sn, cs = y0[layout.sin], y0[layout.cos]
    scalars = jnp.stack(
        [
            jnp.ones_like(z_tip),
            z_tip,
            hit,
            hit * speed,
            -jnp.sum(mode_work),
            force * z_tip * dt,
            drive * jnp.sum(v_mid) * dt,
            jnp.sum(model.m * model.g * v_mid**2) * dt,
            c_visc * u_mid * u_mid * dt,
            loss,
            energy,
            energy,
        ]
    )
    blocks = [
        -mode_work,
        z * sn[own],
        z * cs[own],
        drive * v_mid * dt,
        model.m * model.g * v_mid**2 * dt,
        mode_energy,
        z * z,
        jnp.ones_like(sn),
        z_tip * sn,
        z_tip * cs,
    ]
    if A.controlled:
        blocks.append(jnp.stack(loop_terms(run, layout, consts, y0, n, dt)))
    extrema = jnp.stack([z_tip, -z_tip, -l, force])
    return jnp.concatenate([scalars] + blocks), extrema


def sample_work(model: Model, layout: Layout, y0, y1, record, force, l, viscous: bool, force_model: str):
    """The work of the sample on each mode over the step from ``y0`` to ``y1`` (states as packed
    vectors or tuples of slots) with the step's impact ``record`` and tip-sample ``force`` at
    t_n: (per-mode work [aJ] as a list, mid-step velocities as a list, the viscous coefficient,
    the mid-step approach speed, the energy the sample takes [aJ]). The work on each mode: the
    force's at the mid-step velocity plus the exact kinetic-energy change of each impulse,
    m dv (v_cross + dv / 2) (the modes' energy balance). The sample's loss is taken in the
    sample's frame instead, where a moving base (a closed loop) does no work: minus the force's
    work over the gap's change, (b' + sum z' - sigma') dt, plus (1 - r^2) m_eff s^2 / 2 per
    impact at approach speed s (the reset law's loss; the modal work adds J (sigma' - b') to it,
    which a base pressing on the sample would turn negative). Shared by the full and the
    loop-only observation, so that both report the same."""
    dt = model.dt
    dv = record[3]
    theta = record[1]
    v_prev = [y0[i] for i in range(layout.v.start, layout.v.stop)]
    v_pre = [y1[i] - dv[k] for k, i in enumerate(range(layout.v.start, layout.v.stop))]  # before the impulse
    v_mid = [0.5 * (a + b) for a, b in zip(v_prev, v_pre, strict=True)]
    u_mid = sum(v_mid) - y0[layout.sigma_rate]
    # the viscous contact force at the mid-step approach speed, as the step applied it
    c_visc = contact_damping(l, a0=model.a0, visc=model.visc, model=force_model) if viscous else jnp.zeros_like(l)
    f_sample = force - c_visc * u_mid
    work = []
    for k in range(len(v_mid)):
        v_cross = v_pre[k] + (v_pre[k] - v_prev[k]) * (theta - 0.5)  # the kick's velocity at the crossing
        work.append(f_sample * v_mid[k] * dt + model.m[k] * dv[k] * (v_cross + 0.5 * dv[k]))
    base_rate = (y1[layout.loop.start] - y0[layout.loop.start]) / dt if layout.n_loop else 0.0
    hit, speed = record[0], record[2]
    loss = -f_sample * (u_mid + base_rate) * dt + hit * 0.5 * (1.0 - model.restitution**2) * model.m_eff * speed**2
    return work, v_mid, c_visc, u_mid, loss


def loop_terms(run: Run, layout: Layout, consts, y0, n, dt):
    """The closed-loop terms of the step from ``y0`` (order of `Acc.LOOP`, unweighted): from the
    step's input, as the loop reads it (or as the reference detector does, `LoopSpec.reference`)."""
    sigma = y0[layout.sigma]
    b = y0[layout.loop.start]
    amplitude = measured_amplitude(run.loop, y0[layout.loop], sigma)
    e = consts.setpoint - amplitude
    topo = b - consts.setpoint - sigma
    lost = (amplitude > 0.5 * (consts.setpoint + consts.free_amplitude)).astype(dt.dtype)
    t = n.astype(dt.dtype) * dt
    return e * e * dt, jnp.abs(e) * dt, t * jnp.abs(e) * dt, topo * topo, topo, lost


def tone_taper(n, run: Run, dtype):
    """The lock-in's weight of step ``n`` per tone, (K,): (4u(1-u))^2 over each tone's window
    (u from 0 to 1 across it), 0 outside. Smooth like a Hann window, so that a strong tone (mode
    1 in bimodal runs) does not leak into a weak one's projection."""
    start = jnp.asarray(run.tone_window_start)
    length = run.n_steps - start
    u = (n - start + 0.5).astype(dtype) / length.astype(dtype)
    return jnp.where((u > 0) & (u < 1), (4.0 * u * (1.0 - u)) ** 2, 0.0)


def weights(n, run: Run, A: Acc, dtype):
    """Per-term weights of the sums at step ``n``: window masks, a taper per tone for the lock-in."""
    w = (n >= run.window_start).astype(dtype)
    wk = tone_taper(n, run, dtype)
    own = A.own_tones()
    n_s = len(A.SUMS)
    # stored energy at the window's first and last step, both from the mid-step velocity
    first, last = (n == run.window_start).astype(dtype), (n == run.n_steps - 1).astype(dtype)
    return jnp.concatenate(
        [
            jnp.broadcast_to(w, (n_s - 2,)),
            first[None],
            last[None],
            jnp.broadcast_to(w, (A.n_modes,)),
            wk[own],
            wk[own],
            jnp.broadcast_to(w, (A.n_modes,)),
            jnp.broadcast_to(w, (A.n_modes,)),
            jnp.broadcast_to(last - first, (A.n_modes,)),
            jnp.broadcast_to(w, (A.n_modes,)),
            wk,
            wk,
            wk,
            jnp.broadcast_to(w, (len(A.LOOP) if A.controlled else 0,)),
        ]
    )


def record_taper(m, k: int, dtype):
    """The Hann weight of a trace record's ``m``-th step (of ``k``): sin^2(pi (m + 1/2) / k)."""
    return jnp.sin(jnp.pi * (jnp.asarray(m).astype(dtype) + 0.5) / k) ** 2


def record_scale(k: int) -> float:
    """2 / the sum of a record's Hann weights: what turns the weighted sums into amplitudes."""
    return 2.0 / float(np.sum(np.sin(np.pi * (np.arange(k) + 0.5) / k) ** 2))


def record_harmonics(ys, z_tip, layout: Layout, k: int):
    """First harmonic of the deflection at each tone over each trace record of ``k`` steps,
    Hann-tapered (so that a strong tone does not leak into a weak one): (records, K, 2) as
    (A cos phi, A sin phi) per tone, the phase convention of `afmjax.observables`. Meaningful
    when a record spans several periods of the tone: these are an image's material channels.
    ``ys`` the emitted states (records x k, state), ``z_tip`` their deflections."""
    rec = ys.shape[0] // k
    w = record_taper(jnp.arange(k), k, z_tip.dtype)
    wz = (w * z_tip.reshape(rec, k))[:, :, None]
    sn = jnp.sum(wz * ys[:, layout.sin].reshape(rec, k, -1), axis=1)
    cs = jnp.sum(wz * ys[:, layout.cos].reshape(rec, k, -1), axis=1)
    scale = record_scale(k)
    return jnp.stack([scale * sn, scale * cs], axis=2)
