r"""The throughput path: fused, batch-last, fixed-step closed loops.

:func:`batched_rollout` runs a batch of closed loops (any of plant, gains and trajectory
batched along a leading axis, as with ``jax.vmap(rollout, in_axes=...)``) and returns the
same :class:`~biglide_jax.Rollout` as that vmap would, for fixed-step solver settings
(``SolverConfig(dt=...)``), continuous control and metrics only (``n_save = 0``). It is
pure: jit it, differentiate it in forward or reverse mode.

Why it is faster than ``vmap(rollout)`` (each point measured, see ``BENCHMARKS.md``):

* **Fused vector field.** Plant, measurement, controller, reference and cost are written
  out once, component by component (``x``, ``y`` as separate arrays), with the constants
  of the model (masses, ``lambda_i``, ``k_i`` ...) computed once per rollout instead of at
  every evaluation, every 2x2 solve in closed form, and the expensive elementwise
  functions grouped so XLA evaluates each group in one pass: one ``rsqrt`` for
  ``1/C``, ``1/y`` and the determinant of the linkage's mass matrix, one ``tanh`` for the
  switching function and the friction, one ``exp`` for the Stribeck curve.
* **Batch-last layout.** The state of the whole batch is one ``(n, B)`` array, the batch
  the minor (contiguous) axis, so every kernel XLA emits is a vectorised loop over
  members; under ``vmap`` the state would be ``(B, n)`` and every stacked derivative an
  interleaved, unvectorised store (twice slower on CPU).
* **No adaptive machinery.** A fixed-step explicit Runge-Kutta step (any of the
  tableaus of ``SolverConfig``) in ``lax.scan``: no error norm, no step-size control,
  no event machinery; the failure check (workspace, stroke, non-finite) is done after
  each step and a failed member is frozen from then on, as diffrax's terminating event
  would.

Semantics are those of :func:`~biglide_jax.rollout` with the same ``SolverConfig``:
the same equations (``tests/test_fastloop.py`` checks the fused field against the
modular one for every plant, controller, friction, measurement and sign option), the
same steps, the same failure bits and times. Combinations without a fused form (a
:class:`~biglide_jax.Path` reference, a user-defined plant or controller) run the
modular vector field in the same batch-last driver.

:class:`BatchRunner` is the host-side wrapper used by ``biglide bench``: it splits any
number of members into chunks of a few fixed sizes (one compilation per size, not per
batch size) and spreads each chunk over the local devices (both cores of a CPU when
``XLA_FLAGS=--xla_force_host_platform_device_count=2`` is set before JAX starts).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._closedloop import (
    FLAG_SOLVER, Rollout, SolverConfig, ClosedLoop, initial_state,
)
from ..controllers import CTC, SMC, PIDJoint, PIDOp, SMCBackstepping
from .._errors import ConfigError
from ..model._kinematics import FLAG_HIGH, FLAG_LOW, FLAG_STROKE, _TINY
from ..plants import ElasticPlant, RigidPlant
from ..plants._base import FLAG_NONFINITE
from ..plants._friction import TAU_STICK, V_STICK
from ..trajectories._trajectories import Hold, Quintic

# --------------------------------------------------------------------------------------
# Constants of one use of the rigid model (nominal, payload, or linkage), per rollout
# --------------------------------------------------------------------------------------


class _Model(NamedTuple):
    a2: Any
    m: Any
    jt: Any
    k1: Any
    k2: Any
    m11: Any
    m21: Any
    pg: Any  # (m + lam1 + lam2) g / 2
    c1: Any  # (k1 a^2 + Jt) / 2
    c2: Any  # -(k2 a^2 + Jt) / 2


def _model(p, m, m1, m2) -> _Model:
    lam1, lam2 = p.ms1 / p.a, p.ms2 / p.a
    jt = p.J1 + p.J2
    k1 = 2.0 * m1 - 3.0 * lam1 - lam2
    k2 = 2.0 * m2 - 3.0 * lam2 - lam1
    a2 = p.a * p.a
    return _Model(a2=a2, m=m, jt=jt, k1=k1, k2=k2, m11=m1 + 0.5 * (m - lam1 + lam2),
                  m21=m2 + 0.5 * (m - lam2 + lam1), pg=0.5 * (m + lam1 + lam2) * p.g,
                  c1=0.5 * (k1 * a2 + jt), c2=-0.5 * (k2 * a2 + jt))


def _geometry_inputs(md: _Model, y):
    """What the rsqrt group needs for a pose of height y: a^2 - y^2 and y (both clipped)."""
    r = jnp.maximum(md.a2 - y * y, _TINY * _TINY)
    ys = jnp.maximum(y, _TINY)
    return r, ys


def _mass_n(md: _Model, y, dy, C, iC, iy):
    """M (m11, m12, m21, m22) and N (n1, n2) of MODEL.md, with C, 1/C and 1/y given."""
    mc2 = md.m * C * C + md.jt
    inv = 0.5 * iC * iy
    f1 = (md.k1 * y * y + mc2) * inv
    f2 = -(md.k2 * y * y + mc2) * inv
    pp = md.pg * C * iy
    v = dy * dy * iC * iC * iC
    return (md.m11, f1, md.m21, f2), (md.c1 * v + pp, md.c2 * v - pp)


def _det_poly(md: _Model, y, C2):
    """Q(y) with det M = -Q / (2 C y): the 2x2 mass matrix's determinant, given C^2."""
    mc2 = md.m * C2 + md.jt
    return md.m11 * (md.k2 * y * y + mc2) + md.m21 * (md.k1 * y * y + mc2)


def _unstack(x):
    """The rows of x, with ``lax.split`` (whose transpose is one concatenate, where
    indexing rows would transpose to a sum of zero-padded copies in reverse-mode AD)."""
    return [r.reshape(r.shape[1:]) for r in jax.lax.split(x, (1,) * x.shape[0], axis=0)]


def _group(fn, args, grouped=True):
    """``fn`` applied to several arrays in one elementwise pass (one XLA kernel), or, with
    ``grouped=False``, to each on its own (better for reverse-mode AD: the transpose of
    the stacking is a concatenate per pass that XLA does not fuse away)."""
    if not grouped:
        return [fn(a) for a in args]
    return _unstack(fn(jnp.stack(jnp.broadcast_arrays(*args))))


def _c2(v):
    """The two components of a per-axis leaf (shape (..., 2)) as arrays of shape (...)."""
    v = jnp.asarray(v)
    return v[..., 0], v[..., 1]


# --------------------------------------------------------------------------------------
# The fused field: plant + measurement + controller + reference + cost
# --------------------------------------------------------------------------------------


class _Coef(eqx.Module):
    """Everything the fused field needs that does not change during a rollout."""

    plant: dict
    ctrl: dict
    gains: dict
    traj: dict


def _fusable(plant, controller, trajectory) -> bool:
    return (type(plant) in (ElasticPlant, RigidPlant)
            and type(controller) in (SMCBackstepping, SMC, CTC, PIDJoint, PIDOp)
            and type(trajectory) in (Quintic, Hold))


def _prepare(plant, controller, gains, trajectory) -> _Coef:
    p = plant.params
    if isinstance(plant, ElasticPlant):
        md = _model(p, p.m + plant.dm, p.m1 - p.m_a, p.m2 - p.m_a)
        pc = dict(md=md, a2=p.a * p.a, k_t=p.k_t, b_t=p.b_t, b=p.b, ima=1.0 / p.m_a, m_a=p.m_a,
                  Gfc=p.Gfc, dG=p.Gfs - p.Gfc, Gfs=p.Gfs, ivs=1.0 / p.vs, ive=1.0 / p.v_eps)
    else:
        pc = dict(md=_model(p, p.m + plant.dm, p.m1, p.m2), a2=p.a * p.a)
    pc.update(y_min=p.y_min, y_top=p.a - p.y_margin, stroke=p.stroke)
    m = controller.model
    cc = dict(md=_model(m, m.m, m.m1, m.m2), a2=m.a * m.a)
    gc = {k: _c2(getattr(gains, k)) for k in gains.KEYS}
    if "eps" in gc:
        gc["ieps"] = tuple(1.0 / e for e in gc["eps"])
    if isinstance(trajectory, Quintic):
        P0 = _c2(trajectory.P0)
        P1 = _c2(trajectory.P1)
        tc = dict(P0=P0, d=(P1[0] - P0[0], P1[1] - P0[1]), imt=1.0 / trajectory.move_time)
    else:
        tc = dict(P0=_c2(trajectory.P))
    return _Coef(pc, cc, gc, tc)


def _reference(kind, tc, t):
    if kind == "hold":
        zero = (0.0 * tc["P0"][0], 0.0 * tc["P0"][1])
        return tc["P0"], zero, zero
    imt = tc["imt"]
    tau = jnp.clip(t * imt, 0.0, 1.0)
    s = tau ** 3 * (10.0 + tau * (-15.0 + 6.0 * tau))
    ds = 30.0 * tau ** 2 * (1.0 - tau) ** 2 * imt
    dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) * imt * imt
    P0, d = tc["P0"], tc["d"]
    return ((P0[0] + d[0] * s, P0[1] + d[1] * s), (d[0] * ds, d[1] * ds),
            (d[0] * dds, d[1] * dds))


class _Fused(eqx.Module):
    """The closed-loop vector field of one (plant, controller, trajectory) combination.

    Works on a state given as a tuple of arrays of any common shape (the batch), with
    coefficients that broadcast against it; returns the derivative as a tuple.
    """

    plant: tuple = eqx.field(static=True)  # (kind, friction, measurement)
    controller: tuple = eqx.field(static=True)  # (name, sign, n_state)
    trajectory: str = eqx.field(static=True)  # "quintic" or "hold"
    # One pass per elementwise function (forward: measured +0 to +9 %) or one call per
    # argument (the continuous adjoint's linearisations: 10-15 % faster, BENCHMARKS.md).
    grouped: bool = eqx.field(static=True, default=True)

    def __call__(self, coef: _Coef, t, z):
        kind, friction, measurement = self.plant
        cname, sign, n_c = self.controller
        pc, cc, g = coef.plant, coef.ctrl, coef.gains
        Pd, dPd, ddPd = _reference(self.trajectory, coef.traj, t)
        if kind == "elastic":
            qa, P, dqa, dP = (z[0], z[1]), (z[2], z[3]), (z[4], z[5]), (z[6], z[7])
            c = z[8:8 + n_c]
        else:
            P, dP = (z[0], z[1]), (z[2], z[3])
            c = z[4:4 + n_c]
        y, dy = P[1], dP[1]
        # -- the measured pose (link / rigid: the true one; motor: DGM of the actuators)
        motor = kind == "elastic" and measurement == "motor"
        if motor:
            half = 0.5 * (qa[1] - qa[0])
            yh = jnp.sqrt(jnp.maximum(pc["a2"] - half * half, _TINY * _TINY))
            Ph = (0.5 * (qa[0] + qa[1]), yh)
        else:
            Ph = P
        # -- one rsqrt for every 1/C, C and 1/y the loop needs (plus 1/Q of the plant)
        rp, ysp = _geometry_inputs(pc["md"], y)
        group = [rp, ysp * ysp]
        uses_model = cname in ("smc-bs", "smc", "ctc", "pid-op")
        if uses_model:
            rm, ysm = _geometry_inputs(cc["md"], Ph[1])
            group += [rm, ysm * ysm]
        if motor:
            rh = jnp.maximum(pc["a2"] - Ph[1] * Ph[1], _TINY * _TINY)
            ysh = jnp.maximum(Ph[1], _TINY)
            group += [rh, ysh * ysh]
        if cname == "pid-joint":
            rd = jnp.maximum(cc["a2"] - Pd[1] * Pd[1], _TINY * _TINY)
            group += [rd]
        # The plant's det polynomial Q needs C^2 = rp only, so 1/|Q| joins the group.
        mdp = pc["md"]
        Q = _det_poly(mdp, y, rp)
        group += [Q * Q]
        it = iter(_group(jax.lax.rsqrt, group, self.grouped))
        iCp = next(it)
        iyp = next(it)
        Cp = rp * iCp
        if uses_model:
            iCm = next(it)
            iym = next(it)
            Cm = rm * iCm
        if motor:
            iCh = next(it)
            iyh = next(it)
            Ch = rh * iCh
        if cname == "pid-joint":
            iCd = next(it)
            Cd = rd * iCd
        iQ = jnp.sign(Q) * next(it)
        # -- the measured velocities and joint coordinates
        if motor:
            s_h = 0.5 * Ch * iyh
            dPh = (0.5 * (dqa[0] + dqa[1]), s_h * (dqa[0] - dqa[1]))
            qh, dqh = qa, dqa
        else:
            dPh = dP
            r = y * iCp
            qh = (P[0] - Cp, P[0] + Cp)
            dqh = (dP[0] + r * dP[1], dP[0] - r * dP[1])
        # -- the controller, with its tanh (if any) grouped with the friction's
        sliding = cname in ("smc-bs", "smc")
        tanh_args = []
        if sliding:
            e = (Ph[0] - Pd[0], Ph[1] - Pd[1])
            de = (dPh[0] - dPd[0], dPh[1] - dPd[1])
            kk = g["k"] if cname == "smc-bs" else g["lam"]
            S = (de[0] + kk[0] * e[0], de[1] + kk[1] * e[1])
            if sign == "tanh":
                tanh_args += [S[0] * g["ieps"][0], S[1] * g["ieps"][1]]
        smooth = kind == "elastic" and friction == "smooth"
        if smooth:
            tanh_args += [dqa[0] * pc["ive"], dqa[1] * pc["ive"]]
        th = _group(jnp.tanh, tanh_args, self.grouped) if tanh_args else None
        k_th = 0
        if sliding:
            if sign == "tanh":
                sw = (th[0], th[1])
                k_th = 2
            elif sign == "sat":
                sw = tuple(jnp.clip(S[i] * g["ieps"][i], -1.0, 1.0) for i in range(2))
            else:
                sw = (jnp.sign(S[0]), jnp.sign(S[1]))
            if cname == "smc-bs":
                acc = tuple(ddPd[i] - g["k"][i] * de[i] - e[i] - g["gamma"][i] * sw[i]
                            - g["beta"][i] * S[i] for i in range(2))
            else:
                acc = tuple(ddPd[i] - g["lam"][i] * de[i] - g["k"][i] * S[i] - g["eta"][i] * sw[i]
                            for i in range(2))
            dc = ()
        elif cname == "ctc":
            e = (Pd[0] - Ph[0], Pd[1] - Ph[1])
            de = (dPd[0] - dPh[0], dPd[1] - dPh[1])
            acc = tuple(ddPd[i] + g["kd"][i] * de[i] + g["kp"][i] * e[i] + g["ki"][i] * c[i]
                        for i in range(2))
            dc = e
        if cname in ("smc-bs", "smc", "ctc"):
            (m11, m12, m21, m22), (n1, n2) = _mass_n(cc["md"], Ph[1], dPh[1], Cm, iCm, iym)
            F = (m11 * acc[0] + m12 * acc[1] + n1, m21 * acc[0] + m22 * acc[1] + n2)
        elif cname == "pid-op":
            ep = (Pd[0] - Ph[0], Pd[1] - Ph[1])
            dep = (dPd[0] - dPh[0], dPd[1] - dPh[1])
            Fo = tuple(g["gp"][i] * ep[i] + g["gd"][i] * dep[i] + g["gi"][i] * c[i] for i in range(2))
            s_m = 0.5 * Cm * iym
            F = (0.5 * Fo[0] + s_m * Fo[1], 0.5 * Fo[0] - s_m * Fo[1])
            dc = ep
        elif cname == "pid-joint":
            # igm / joint_velocity of the reference with the nominal model (no 1/y needed)
            rdv = Pd[1] * iCd
            qd = (Pd[0] - Cd, Pd[0] + Cd)
            dqd = (dPd[0] + rdv * dPd[1], dPd[0] - rdv * dPd[1])
            eq = (qd[0] - qh[0], qd[1] - qh[1])
            deq = (dqd[0] - dqh[0], dqd[1] - dqh[1])
            F = tuple(g["gp"][i] * eq[i] + g["gd"][i] * deq[i] + g["gi"][i] * c[i] for i in range(2))
            dc = eq
        # -- the plant
        (l11, l12, l21, l22), (ln1, ln2) = _mass_n(mdp, y, dy, Cp, iCp, iyp)
        idet = -2.0 * Cp * jnp.maximum(y, _TINY) * iQ  # 1 / det M, det M = -Q / (2 C y)
        if kind == "elastic":
            r = y * iCp
            q = (P[0] - Cp, P[0] + Cp)
            dq = (dP[0] + r * dP[1], dP[0] - r * dP[1])
            gt = tuple(pc["k_t"] * (qa[i] - q[i]) + pc["b_t"] * (dqa[i] - dq[i]) for i in range(2))
            applied = tuple(F[i] - pc["b"] * dqa[i] - gt[i] for i in range(2))
            if friction == "none":
                ddqa = tuple(applied[i] * pc["ima"] for i in range(2))
            else:
                w = [dqa[i] * pc["ivs"] for i in range(2)]
                ex = _group(jnp.exp, [-w[0] * w[0], -w[1] * w[1]], self.grouped)
                mag = tuple(pc["Gfc"] + pc["dG"] * ex[i] for i in range(2))
                if friction == "smooth":
                    gf = tuple(mag[i] * th[k_th + i] for i in range(2))
                else:  # Karnopp stick-slip, as _friction.exact_friction
                    gf = tuple(jnp.where(jnp.abs(dqa[i]) < V_STICK,
                                         jnp.clip(applied[i] + pc["m_a"] * dqa[i] / TAU_STICK,
                                                  -pc["Gfs"], pc["Gfs"]),
                                         mag[i] * jnp.sign(dqa[i])) for i in range(2))
                ddqa = tuple((applied[i] - gf[i]) * pc["ima"] for i in range(2))
            r0, r1 = gt[0] - ln1, gt[1] - ln2
            ddP = ((l22 * r0 - l12 * r1) * idet, (l11 * r1 - l21 * r0) * idet)
            dx = (dqa[0], dqa[1], dP[0], dP[1], ddqa[0], ddqa[1], ddP[0], ddP[1])
        else:
            r0, r1 = F[0] - ln1, F[1] - ln2
            ddP = ((l22 * r0 - l12 * r1) * idet, (l11 * r1 - l21 * r0) * idet)
            dx = (dP[0], dP[1], ddP[0], ddP[1])
        cost = (jnp.abs(Pd[0] - P[0]), jnp.abs(Pd[1] - P[1]), F[0] * F[0], F[1] * F[1])
        return dx + tuple(dc) + cost


def _fused_for(plant, controller, trajectory) -> _Fused:
    if isinstance(plant, ElasticPlant):
        pk = ("elastic", plant.friction, plant.measurement)
    else:
        pk = ("rigid", None, None)
    ck = (controller.name, controller.sign, controller.n_state)
    return _Fused(pk, ck, "hold" if isinstance(trajectory, Hold) else "quintic")


# --------------------------------------------------------------------------------------
# Failure flags of a batch-last plant state (as AbstractPlant.failure_flags)
# --------------------------------------------------------------------------------------


def _flags(plant, pc, comps):
    if isinstance(plant, ElasticPlant):
        qa, y = (comps[0], comps[1]), comps[3]
    else:
        y = comps[1]
        C = jnp.sqrt(jnp.maximum(pc["a2"] - y * y, _TINY * _TINY))
        qa = (comps[0] - C, comps[0] + C)
    bad_y = ~jnp.isfinite(y)
    low = (y <= pc["y_min"]) | bad_y
    high = (y >= pc["y_top"]) | bad_y
    out = (jnp.abs(qa[0]) > pc["stroke"]) | (jnp.abs(qa[1]) > pc["stroke"])
    finite = jnp.isfinite(comps[0])
    for v in comps[1:]:
        finite = finite & jnp.isfinite(v)
    return (FLAG_LOW * low + FLAG_HIGH * high + FLAG_STROKE * out
            + FLAG_NONFINITE * ~finite).astype(jnp.int32)


def _generic_flags(plant, axis, X):
    """Failure flags of a batch-last plant state with the plant's own method (vmapped)."""
    return jax.vmap(lambda pl, x: pl.failure_flags(x), in_axes=(axis, 1))(plant, X)


# --------------------------------------------------------------------------------------
# The fixed-step explicit Runge-Kutta driver
# --------------------------------------------------------------------------------------


def _tableau(cfg: SolverConfig):
    tab = cfg.make_solver().tableau
    # Python floats (weakly typed: they keep a float32 state float32)
    a = [[float(v) for v in np.asarray(row)] for row in tab.a_lower]
    b = [float(v) for v in np.asarray(tab.b_sol)]
    c = [0.0] + [float(v) for v in np.asarray(tab.c)]
    s = len(b)
    # Only the stages the solution (or a needed later stage) uses are evaluated: e.g. the
    # 7th (FSAL, error-estimate) stage of Tsit5 is not needed with fixed steps.
    need = [bool(b[i] != 0.0) for i in range(s)]
    for i in range(s - 1, 0, -1):
        if need[i]:
            for j in range(i):
                if a[i - 1][j] != 0.0:
                    need[j] = True
    return a, b, c, need


def _rk_step(f, a, b, c, need, t, h, Z):
    ks = []
    for i in range(len(b)):
        if not need[i]:
            ks.append(None)
            continue
        zi = Z
        for j in range(i):
            if a[i - 1][j] != 0.0:
                zi = zi + (h * a[i - 1][j]) * ks[j]
        ks.append(f(t + c[i] * h, zi))
    inc = None
    for i in range(len(b)):
        if b[i] != 0.0:
            term = b[i] * ks[i]
            inc = term if inc is None else inc + term
    return Z + h * inc


def _batch_size(args, axes) -> int:
    for arg, ax in zip(args, axes):
        if ax is not None:
            leaves = [x for x in jax.tree.leaves(arg) if hasattr(x, "shape") and x.ndim > 0]
            if leaves:
                return leaves[0].shape[0]
    raise ConfigError("batched_rollout needs at least one of plant, gains, trajectory batched "
                      "(in_axes 0); for one rollout use rollout()")


def _normalise_axes(in_axes):
    axes = (in_axes,) * 3 if in_axes is None or isinstance(in_axes, int) else tuple(in_axes)
    if len(axes) != 3 or any(ax not in (None, 0) for ax in axes):
        raise ConfigError(f"in_axes = {in_axes!r}: give 0 or None for each of (plant, gains, "
                          "trajectory)")
    return axes


def batched_rollout(plant, controller, gains, trajectory, *, in_axes=(None, 0, None),
                    start: str = "equilibrium", solver: SolverConfig = SolverConfig(dt=2e-3),
                    dtype=None, adjoint: str = "checkpoint") -> Rollout:
    """Closed loops of a batch, as ``jax.vmap(rollout, in_axes)`` but faster (module doc).

    ``in_axes``: for each of ``(plant, gains, trajectory)``, 0 (stacked with a leading
    batch axis, e.g. by :func:`~biglide_jax.stack`) or ``None`` (shared by every member);
    the controller is always shared. ``solver`` must have a fixed step ``dt`` for the fast
    path (the default, Tsit5 with 2 ms steps, meets 1e-3 on the criteria of smc-bs / T1;
    halve ``dt`` to check another case); an adaptive one (``dt=None``) falls back to
    ``jax.vmap(rollout)``. ``dtype``
    ``jnp.float32`` integrates in single precision (the equilibrium start is solved in the
    default precision first; twice as fast, but on smc-bs / T1 IAE_y is then off by about
    1 %: check it is accurate enough for the use). ``adjoint`` is how reverse-mode AD
    runs the loop backwards (:func:`_scan_steps`): ``"checkpoint"`` (default: the exact
    derivative of the discrete scheme, each step recomputed; forward mode works too),
    ``"store"`` (every step's intermediates stored) or ``"continuous"`` (the continuous
    adjoint, integrated backwards by RK4 on the same grid: the fastest measured gradient,
    accurate to the order of the integration; reverse mode only).

    Returns a :class:`~biglide_jax.Rollout` whose arrays have a leading batch axis.
    """
    pa, ga, ta = _normalise_axes(in_axes)
    if solver.dt is None:
        from ._closedloop import rollout

        def one(pl, g, tr):
            return rollout(pl, controller, g, tr, start=start, solver=solver)

        return jax.vmap(one, in_axes=(pa, ga, ta))(plant, gains, trajectory)
    _batch_size((plant, gains, trajectory), (pa, ga, ta))  # refuses an unbatched call
    x0, c0, flag0 = _start_states(plant, controller, gains, trajectory, (pa, ga, ta), start)
    return _integrate(plant, controller, gains, trajectory, x0, c0, flag0, (pa, ga, ta), solver,
                      dtype, adjoint)


def _start_states(plant, controller, gains, trajectory, axes, start):
    """The initial states of a batch (vmapped :func:`initial_state`): arrays [B, ...]."""
    return jax.vmap(lambda pl, g, tr: initial_state(pl, controller, g, tr.start, start),
                    in_axes=axes)(plant, gains, trajectory)


ADJOINTS = ("checkpoint", "store", "continuous")


def _scan_steps(advance, field, h, first, count, coef, carry, ftype, adjoint):
    """Steps ``first .. first + count - 1`` (all of size ``h``, step ``k`` starting at
    ``t = k h``) of ``carry <- advance(coef, carry, t, h)`` in one ``lax.scan``.

    Reverse-mode AD of the loop, by ``adjoint``:

    * ``"checkpoint"`` (default): JAX's autodiff of the scan, each step
      ``jax.checkpoint``-ed: the exact derivative of the discrete scheme, memory one state
      per step and member. Forward mode works too.
    * ``"store"``: the same, every step's intermediates stored (more memory, slower here).
    * ``"continuous"``: the continuous adjoint, reverse mode only. The forward pass keeps
      each step's start state; the backward pass integrates

          d lambda / dt = -(df/dZ)^T lambda,   d mu / dt = -(df/dcoef)^T lambda,

      from ``lambda(T) = dJ/dZ(T)`` down to the segment's start with classical RK4 on the
      same grid, ``Z`` between two stored states given by the cubic Hermite interpolant of
      the states and their derivatives (error O(h^4), as the adjoint's; e.g. Hairer,
      Norsett & Wanner, *Solving ODEs I*, II.6, dense output). The result is the gradient
      of the continuous-time criteria to the order of the integration, not the exact
      derivative of the discrete scheme (``"checkpoint"``); as dt shrinks both converge
      to the same gradient (``tests/test_fastloop.py``). Per step it costs two
      linearisations of the field (at ``t_k``, shared with the next step backwards, and at
      the midpoint, shared by two stages), four transposes of df/dZ and two of df/dcoef;
      up to ``_JACOBIAN_MAX_BATCH`` members df/dZ is formed explicitly instead, for all
      points at once (:func:`_adjoint_by_jacobians`, the same numbers to rounding).
      Measured about 2x a forward rollout at batch 1 and 3.4-4.0x at batch 256, against
      8.6-12.7x for ``"checkpoint"``, at a similar accuracy (``BENCHMARKS.md``). A member
      that fails is frozen by the forward pass; its adjoint stops there too.
    """
    ks = jnp.arange(first, first + count)

    def t_of(k):
        return k.astype(ftype) * h

    if adjoint not in ADJOINTS:
        raise ConfigError(f"unknown adjoint {adjoint!r}; allowed: {', '.join(ADJOINTS)}")
    if adjoint != "continuous":
        def step(c, k):
            return advance(coef, c, t_of(k), h), None

        return jax.lax.scan(jax.checkpoint(step) if adjoint == "checkpoint" else step, carry, ks)[0]
    return _continuous_adjoint_scan(advance, field, h, t_of, ks, coef, carry)


# Up to this batch size the continuous adjoint forms df/dZ explicitly (vectorised over
# all points, forward mode) and runs its reverse loop on small matrix-vector products;
# above it, the loop transposes the field at each point. A small batch's reverse loop is
# bound by the number of kernels per step, a large one's by arithmetic, which the
# explicit Jacobians multiply (8 directions per point): measured 1.9-2.0x a forward
# rollout against 3.6-3.7x at batch 1, 2.1-2.2x against 2.8x at 8, 3.9-4.1x against
# 3.3-3.4x at 16 (BENCHMARKS.md).
_JACOBIAN_MAX_BATCH = 8


def _adjoint_rk4_step(h, lam, lam_m, a1, T0, Tm, live):
    """One classical RK4 step of d lambda/dt = -(df/dZ)^T lambda from t + h down to t.

    ``lam`` is lambda(t + h), ``lam_m`` the same with frozen members zeroed, ``a1`` the
    first stage (df/dZ^T lam_m at t + h); ``T0`` and ``Tm`` apply df/dZ^T at t and at the
    midpoint. Returns lambda(t) (unchanged where not ``live``) and the stage cotangents
    u2, u3, u4, from which the coefficients' cotangent follows.
    """
    u2 = lam_m + (0.5 * h) * a1
    a2 = Tm(u2)
    u3 = lam_m + (0.5 * h) * a2
    a3 = Tm(u3)
    u4 = lam_m + h * a3
    a4 = T0(u4)
    lam0 = jnp.where(live, lam + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4), lam)
    return lam0, (u2, u3, u4)


def _adjoint_by_jacobians(f, var, h, ts, t_T, Zs, ZT, alive, ok_pt, ok_mid, ok_T, lam_T, safe):
    """The continuous adjoint of :func:`_continuous_adjoint_scan` (the same scheme, the same
    points, the same masking) with df/dZ formed explicitly.

    All the linearisation points are known before the reverse loop starts (the stored
    states and their Hermite midpoints), so their Jacobians come from one forward-mode
    pass vectorised over points and members; the loop then applies them to lambda as
    small dense products, and the coefficients' cotangent is one reverse pass over all
    points after it, on the stage cotangents the loop hands out.
    """
    count, n_rows, B = Zs.shape
    n_z = n_rows - 4  # the last four rows (the criteria) do not enter the field

    def field_at(v, t, Z):
        return jax.vmap(lambda t_, Z_: f(v, t_, Z_))(t, Z)

    P = jnp.concatenate([safe(Zs, ok_pt), safe(ZT, ok_T)[None]])  # (count + 1, rows, B)
    tP = jnp.concatenate([ts, t_T[None]])
    fP = field_at(var, tP, P)
    Z_next = jnp.concatenate([Zs[1:], ZT[None]])
    Zm = safe(0.5 * (Zs + Z_next) + (0.125 * h) * (fP[:-1] - fP[1:]), ok_mid)  # cubic Hermite
    tm = ts + 0.5 * h
    basis = jnp.broadcast_to(jnp.eye(n_rows, dtype=Zs.dtype)[:n_z, :, None], (n_z, n_rows, B))

    def jac(t, Z):
        """J[r, :, b] = d f(t, Z)[:, b] / d Z[r, b] for the rows r that enter the field."""
        return jax.vmap(lambda dZ: jax.jvp(lambda Z_: f(var, t, Z_), (Z,), (dZ,))[1])(basis)

    JP = jax.vmap(jac)(tP, P)
    JM = jax.vmap(jac)(tm, Zm)
    pad = jnp.zeros((n_rows - n_z, B), Zs.dtype)

    def T(J, u):  # (df/dZ)^T u
        return jnp.concatenate([jnp.sum(J * u[None], axis=1), pad])

    def body(c, x):
        lam, lam_m, a1 = c
        J0, Jm, live, ok0 = x
        lam0, (u2, u3, u4) = _adjoint_rk4_step(h, lam, lam_m, a1, lambda u: T(J0, u),
                                                lambda u: T(Jm, u), live[None, :])
        lam0_m = jnp.where(ok0[None, :], lam0, 0.0)
        return (lam0, lam0_m, T(J0, lam0_m)), ((h / 6.0) * (u4 + lam0_m), (h / 3.0) * (u2 + u3))

    lam_Tm = jnp.where(ok_T[None, :], lam_T, 0.0)
    (lam0, lam_m0, _), (C, Cm) = jax.lax.scan(body, (lam_T, lam_Tm, T(JP[-1], lam_Tm)),
                                              (JP[:-1], JM, alive, ok_pt), reverse=True)
    # the last iteration's "next stage 1" belongs to no step of this segment
    C = jnp.concatenate([C.at[0].add(-(h / 6.0) * lam_m0), (h / 6.0) * lam_Tm[None]])
    _, vjp = jax.vjp(lambda v: (field_at(v, tP, P), field_at(v, tm, Zm)), var)
    return vjp((C, Cm))[0], lam0, None, None


def _continuous_adjoint_scan(advance, field, h, t_of, ks, coef, carry):
    """The scan of :func:`_scan_steps` with the continuous adjoint as its VJP."""
    # Only the inexact leaves of coef are differentiable; which of them the outer
    # derivative perturbs is known in fwd (symbolic zeros), and only those get cotangents,
    # so constants shared by the batch cost no per-step reductions.
    diff, static = eqx.partition(coef, eqx.is_inexact_array)
    perturbed = {}

    def scan(d, c0):
        co = eqx.combine(d, static)
        return jax.lax.scan(lambda c, k: (advance(co, c, t_of(k), h), (c[0], c[1])), c0, ks)

    @jax.custom_vjp
    def run(d, Z0, f0, te0):
        return scan(d, (Z0, f0, te0))[0]

    def fwd(d, Z0, f0, te0):
        perturbed["d"] = jax.tree.map(lambda x: x.perturbed, d)
        d, Z0, f0, te0 = jax.tree.map(lambda x: x.value, (d, Z0, f0, te0))
        out, (Zs, Fs) = scan(d, (Z0, f0, te0))
        return out, (d, Zs, Fs, out[0], out[1])

    def bwd(res, g):
        d, Zs, Fs, ZT, FT = res
        lam_T = g[0]
        if isinstance(lam_T, jax.custom_derivatives.SymbolicZero):
            lam_T = jnp.zeros(lam_T.shape, lam_T.dtype)
        var, const = eqx.partition(d, perturbed["d"])

        def f(v, t, Z):
            return field(eqx.combine(eqx.combine(v, const), static), t, Z)

        def lin(t, Z):
            """f(t, Z) and its VJP (one linearisation, several uses). A use that keeps only
            one of the two cotangents (for the coefficients, for Z) costs only its part:
            XLA removes the other."""
            return jax.vjp(lambda v, Z_: f(v, t, Z_), var, Z)

        def dZ(vjp, u):
            return vjp(u)[1]

        def dcoef(vjp, u):
            return vjp(u)[0]

        # Masking. A member frozen (failed) before step k has lambda constant across it
        # and adds nothing to mu. Rather than masking every stage's cotangent (measured
        # 17 % of the gradient at batch 256), lambda is masked once where it enters a
        # step's stages (``lam_m``: zero for a frozen member, so all its stage cotangents
        # are zero) and restored once at the step's end. That needs finite linearisation
        # points: a frozen member's state, and a state flagged non-finite (a member that
        # blew up; its last step's adjoint is then not meaningful), is replaced by the
        # segment's (finite) start, so that a zero cotangent never meets an inf.
        Z_safe = Zs[0]

        def safe(Z, ok):
            return jnp.where(ok[..., None, :], Z, Z_safe)

        Fp = jnp.concatenate([Fs[:1], Fs[:-1]])  # the segment's first step has no step before it
        Fn = jnp.concatenate([Fs[1:], FT[None]])  # the flags after each step
        finite_end = (Fn & FLAG_NONFINITE) == 0
        ok_pt = (Fp == 0) & ((Fs & FLAG_NONFINITE) == 0)  # Z_k: step k - 1's last stage
        ok_mid = (Fs == 0) & finite_end  # step k's midpoint
        t_T = t_of(ks[-1]) + h
        ok_T = (Fs[-1] == 0) & ((FT & FLAG_NONFINITE) == 0)
        B = ZT.shape[-1]
        if B <= _JACOBIAN_MAX_BATCH:
            return _adjoint_by_jacobians(f, var, h, t_of(ks), t_T, Zs, ZT, Fs == 0, ok_pt, ok_mid,
                                         ok_T, lam_T, safe)

        # Iteration k runs step k backwards (t_k + h -> t_k) with RK4 on lambda. Its last
        # stage and the first stage of step k - 1 sit at the same point (t_k, Z_k): one
        # linearisation serves both, so a step costs two linearisations (Z_k and the
        # midpoint) and four transposes of df/dZ only. The coefficients' cotangent
        # mu = int (df/dcoef)^T lambda dt is linear in the stage cotangents, so it takes
        # one transpose of df/dcoef per point, on the sum of the stage cotangents there
        # with their RK4 weights (measured 12-17 % faster than a joint transpose per stage).
        def body(c, x):
            # lambda at t_k + h, the same masked by step k's flags, the coefficients'
            # cotangent so far, step k's first stage (df/dZ^T lam_m at t_k + h), and
            # Z, f at t_k + h
            lam, lam_m, mu, a1, Z1, f1 = c
            k, Z0, F0, ok0, okm = x
            t0 = t_of(k)
            alive = (F0 == 0)[None, :]
            f0, vjp0 = lin(t0, safe(Z0, ok0))
            Zm = safe(0.5 * (Z0 + Z1) + (0.125 * h) * (f0 - f1), okm)  # cubic Hermite at t_k + h/2
            _, vjpm = lin(t0 + 0.5 * h, Zm)
            lam0, (u2, u3, u4) = _adjoint_rk4_step(h, lam, lam_m, a1, lambda u: dZ(vjp0, u),
                                                    lambda u: dZ(vjpm, u), alive)
            lam0_m = jnp.where(ok0[None, :], lam0, 0.0)
            # f's cotangents at the midpoint (stages 2 and 3) and at (t_k, Z_k) (this
            # step's stage 4 and the next one's stage 1), with their RK4 weights
            mu = jax.tree.map(lambda acc, x1, x2: acc + x1 + x2, mu,
                              dcoef(vjpm, (h / 3.0) * (u2 + u3)), dcoef(vjp0, (h / 6.0) * (u4 + lam0_m)))
            return (lam0, lam0_m, mu, dZ(vjp0, lam0_m), Z0, f0), None

        Z_Ts = safe(ZT, ok_T)
        fT, vjpT = lin(t_T, Z_Ts)
        lam_Tm = jnp.where(ok_T[None, :], lam_T, 0.0)
        mu_T, a_T = vjpT(lam_Tm)
        mu_T = jax.tree.map(lambda x: (h / 6.0) * x, mu_T)
        init = (lam_T, lam_Tm, mu_T, a_T, ZT, fT)
        # Two steps per loop iteration below batch 128 (batch 32: 3.2x a forward rollout
        # against 3.6x), one from there (batch 256: 4.0x against 4.4x with 512-bit
        # vectors, equal without; measured in BENCHMARKS.md).
        (lam0, lam_m0, mu, _, _, _), _ = jax.lax.scan(
            body, init, (ks, Zs, Fs, ok_pt, ok_mid), reverse=True, unroll=2 if B < 128 else 1)
        # The last iteration's "next stage 1" (lam_m0 at t_0) belongs to no step of this
        # segment: its share of mu comes out again (one linearisation, outside the loop).
        _, vjp_0 = lin(t_of(ks[0]), safe(Zs[0], ok_pt[0]))
        mu = jax.tree.map(jnp.subtract, mu, dcoef(vjp_0, (h / 6.0) * lam_m0))
        return mu, lam0, None, None

    run.defvjp(fwd, bwd, symbolic_zeros=True)
    return run(diff, *carry)


def _integrate(plant, controller, gains, trajectory, x0, c0, flag0, axes, solver, dtype,
               adjoint="checkpoint"):
    """The fixed-step integration of a batch from its initial states (batch-last inside)."""
    pa, ga, ta = axes
    B = x0.shape[0]
    T = float(trajectory.horizon)
    dt = float(solver.dt)
    n = max(1, int(np.ceil(T / dt - 1e-9)))
    n_run = min(n, int(solver.max_steps))
    if n_run == n:
        t_stop = T
    else:
        t_stop = dt if n_run == 1 else n_run * (T / n)

    n_x, n_c = x0.shape[-1], c0.shape[-1]
    ftype = jnp.dtype(dtype) if dtype is not None else x0.dtype
    # Built row by row (not as a transpose, whose column-major layout XLA would carry into
    # the loop): the batch must be the minor axis of the loop state.
    zero = jnp.zeros((B,), ftype)
    Z0 = jnp.stack([x0[:, i].astype(ftype) for i in range(n_x)]
                   + [c0[:, i].astype(ftype) for i in range(n_c)] + [zero] * 4)

    def cast(tree):
        return jax.tree.map(lambda v: v.astype(ftype) if jnp.issubdtype(jnp.result_type(v), jnp.floating)
                            else v, tree)

    # The field and the failure check take their coefficients explicitly (``coef``), so
    # that the continuous adjoint can differentiate the field with respect to them.
    if _fusable(plant, controller, trajectory):
        coef = cast(_prepare(plant, controller, gains, trajectory))
        fused = _fused_for(plant, controller, trajectory)

        def stacked(fused):
            def field(coef, t, Z):
                out = fused(coef, t, tuple(_unstack(Z)))
                return jnp.stack(jnp.broadcast_arrays(*out)).astype(Z.dtype)
            return field

        field = stacked(fused)
        field_adjoint = stacked(dataclasses.replace(fused, grouped=False))

        def flags_of(coef, Z):
            return _flags(plant, coef.plant, tuple(_unstack(Z)[:n_x]))
    else:
        coef = (cast(plant), cast(gains), cast(trajectory))

        def member(t, z, pl, g, tr):
            dx, dc, dcost = ClosedLoop(pl, controller, g, tr).vector_field(
                t, (z[:n_x], z[n_x:n_x + n_c], z[n_x + n_c:]), None)
            return jnp.concatenate([dx, dc, dcost]).astype(z.dtype)

        vfield = jax.vmap(member, in_axes=(None, 1, pa, ga, ta), out_axes=1)

        def field(coef, t, Z):
            return vfield(t, Z, *coef)

        field_adjoint = field

        def flags_of(coef, Z):
            return _generic_flags(coef[0], pa, Z[:n_x])

    a, b, c, need = _tableau(solver)

    def advance(coef, carry, t, h):
        Z, flags, t_end = carry
        Z1 = _rk_step(lambda t_, Z_: field(coef, t_, Z_), a, b, c, need, t, h, Z)
        alive = flags == 0
        Z = jnp.where(alive[None, :], Z1, Z)
        new = jnp.where(alive, flags_of(coef, Z1), flags)
        t_end = jnp.where(alive & (new != 0), t + h, t_end)
        return Z, new, t_end

    # The steps of diffrax's ConstantStepSize: a first step of dt, then step ends at
    # k T / n (n = ceil(T / dt)), the last one exactly at T. When dt divides T, all n
    # steps are dt. Step sizes are Python constants: a traced step size costs XLA 3x here.
    h_u = T / n
    if n == 1:
        segments = [(0, 1, T)]
    elif abs(h_u - dt) <= 1e-12 * dt:
        segments = [(0, n_run, dt)]
    else:
        segments = [(0, 1, dt), (1, 1, 2.0 * h_u - dt), (2, n_run - 2, h_u)]

    carry = (Z0, jnp.zeros((B,), jnp.int32), jnp.full((B,), t_stop, ftype))
    for first, count, h in segments:
        count = min(count, n_run - first)
        if count <= 0:
            continue
        if first == 1:  # the odd second step starts at dt
            carry = advance(coef, carry, jnp.asarray(dt, ftype), h)
        elif count == 1 and first == 0:
            carry = advance(coef, carry, jnp.asarray(0.0, ftype), h)
        else:
            carry = _scan_steps(advance, field_adjoint, h, first, count, coef, carry, ftype, adjoint)
    ZT, flags, t_end = carry
    xT = jnp.stack([ZT[i] for i in range(n_x)], axis=-1).astype(x0.dtype)
    cost = jnp.stack([ZT[n_x + n_c + i] for i in range(4)], axis=-1).astype(x0.dtype)
    solver_flag = FLAG_SOLVER if n_run < n else 0
    flags = flag0 | flags | flags_of(coef, ZT) | jnp.where(flags == 0, solver_flag, 0).astype(jnp.int32)
    return Rollout(iae=cost[:, :2], isv=cost[:, 2:], failure=flags.astype(jnp.int32),
                   t_end=t_end.astype(x0.dtype), state0=x0, final_state=xT)


# --------------------------------------------------------------------------------------
# Host side: fixed chunk sizes (no recompilation per batch size), all local devices
# --------------------------------------------------------------------------------------


def _has_avx512() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            return " avx512f" in f.read()
    except OSError:
        return False


def cpu_xla_flags(devices: int | None = None, vector_width: int | str | None = "auto") -> str:
    """``XLA_FLAGS`` that let one process use every core of a CPU (set before JAX starts).

    ``--xla_force_host_platform_device_count`` makes each core a JAX device, over which
    :class:`BatchRunner` shards the batch (measured on 2 cores: 1.9-2.0x at batch >= 1024,
    but slower below about 100 members, where XLA's per-kernel cost dominates and doubles
    with two devices); ``--xla_cpu_prefer_vector_width=512`` lets XLA use the full AVX-512
    registers (1.27x on the fused loop), added by ``"auto"`` where the CPU has AVX-512.
    Returns the flags to put in the environment (``XLA_FLAGS``) of a new process.
    """
    import os

    n = (os.cpu_count() or 1) if devices is None else int(devices)
    flags = [f"--xla_force_host_platform_device_count={n}"]
    if vector_width == "auto":
        vector_width = 512 if _has_avx512() else None
    if vector_width:
        flags.append(f"--xla_cpu_prefer_vector_width={int(vector_width)}")
    return " ".join(flags)


class BatchRunner:
    """Run any number of members through :func:`batched_rollout` in fixed-size chunks.

    One compiled program per chunk size (``sizes``, per device), reused for every batch
    size: a batch of ``n`` members runs in chunks of the largest size, padded with copies
    of its first member, or in one chunk of the smallest size that holds it. Each chunk
    is split over ``devices`` (default: all local devices) with ``jax.shard_map``; chunks
    are dispatched asynchronously and collected at the end.

    Members are given stacked (a leading axis on the arguments whose ``in_axes`` is 0).
    ``__call__`` returns NumPy arrays keyed ``iae, isv, failure, t_end, state0,
    final_state``.
    """

    def __init__(self, controller, *, in_axes=(None, 0, None), start: str = "equilibrium",
                 solver: SolverConfig = SolverConfig(dt=2e-3), dtype=None,
                 sizes=(1, 8, 64, 256), devices=None):
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        self.controller = controller
        self.axes = _normalise_axes(in_axes)
        self.start, self.solver, self.dtype = start, solver, dtype
        self.devices = list(jax.local_devices() if devices is None else devices)
        self.sizes = tuple(sorted(int(s) for s in sizes))
        self.mesh = Mesh(np.array(self.devices), ("batch",))
        self._batched = NamedSharding(self.mesh, PartitionSpec("batch"))
        self._shared = NamedSharding(self.mesh, PartitionSpec())
        axes = self.axes

        def run(plant, gains, traj):
            return batched_rollout(plant, controller, gains, traj, in_axes=axes,
                                   start=start, solver=solver, dtype=dtype)

        def run(plant, gains, traj):
            # The start states (a Newton solve per member, cheap) on every device, then the
            # integration split over the devices along the batch: no communication at all.
            x0, c0, flag0 = _start_states(plant, controller, gains, traj, axes, start)
            x0, c0, flag0 = jax.lax.with_sharding_constraint((x0, c0, flag0), self._shared)
            spec_b, spec_0 = PartitionSpec("batch"), PartitionSpec()
            specs = tuple(spec_b if ax == 0 else spec_0 for ax in axes) + (spec_b,) * 3

            def local(plant, gains, traj, x0, c0, flag0):
                return _integrate(plant, controller, gains, traj, x0, c0, flag0, axes, solver,
                                  dtype)

            return jax.shard_map(local, mesh=self.mesh, in_specs=specs, out_specs=spec_b,
                                 check_vma=False)(plant, gains, traj, x0, c0, flag0)

        self._run = jax.jit(run)
        # A single member runs on one device (splitting it would only add overhead).
        self._run1 = jax.jit(lambda plant, gains, traj: batched_rollout(
            plant, controller, gains, traj, in_axes=axes, start=start, solver=solver,
            dtype=dtype))

    def chunk_size(self, n: int) -> int:
        nd = len(self.devices)
        if n <= 1 and self.sizes[0] == 1:
            return 1
        for s in self.sizes:
            if n <= s * nd:
                return s * nd
        return self.sizes[-1] * nd

    def compile(self, plant, gains, trajectory, n: int):
        """Compile (or fetch) the program for the chunk that a batch of ``n`` uses."""
        size = self.chunk_size(n)
        args = self._chunk((plant, gains, trajectory), 0, min(n, size), size)
        return (self._run1 if size == 1 else self._run).lower(*args).compile()

    def _chunk(self, args, lo, hi, size):
        def take(tree, ax):
            if ax is None:
                return jax.device_put(tree, self._shared)
            idx = np.concatenate([np.arange(lo, hi), np.full(size - (hi - lo), lo)])
            return jax.device_put(jax.tree.map(lambda x: np.asarray(x)[idx], tree), self._shared)

        return tuple(take(a, ax) for a, ax in zip(args, self.axes))

    def __call__(self, plant, gains, trajectory, n: int | None = None) -> dict:
        args = (plant, gains, trajectory)
        if n is None:
            n = _batch_size(args, self.axes)
        size = self.chunk_size(n)
        run = self._run1 if size == 1 else self._run
        outs = []
        for lo in range(0, n, size):
            hi = min(lo + size, n)
            outs.append((hi - lo, run(*self._chunk(args, lo, hi, size))))
        keys = ("iae", "isv", "failure", "t_end", "state0", "final_state")
        return {k: np.concatenate([np.asarray(getattr(o, k))[:m] for m, o in outs]) for k in keys}
