r"""Reverse-mode differentiation of the fixed-step loop, and the continuous adjoint.

:func:`scan_steps` runs a segment of equal steps in one ``lax.scan``; how reverse-mode AD
runs it backwards is its ``adjoint`` argument (``"checkpoint"``, ``"store"`` or
``"continuous"``, below).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._errors import ConfigError
from .._failure import FLAG_NONFINITE

ADJOINTS = ("checkpoint", "store", "continuous")


def scan_steps(advance, field, h, first, count, coef, carry, ftype, adjoint):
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
      to the same gradient (``tests/test_fixedstep.py``). Per step it costs two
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
    """The scan of :func:`scan_steps` with the continuous adjoint as its VJP."""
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
