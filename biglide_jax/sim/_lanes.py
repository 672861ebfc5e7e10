r"""Adaptive steps on the batch-last layout: every member its own step size.

:func:`integrate_adaptive` integrates a batch of closed loops from their start states,
as the fixed-step driver (:mod:`._fixedstep`) does, on the same packed ``(n, B)`` state
and the same field (``ClosedLoop.field`` through :class:`~._fixedstep._Loop`), with the
step of each member (lane) chosen as diffrax's adaptive solve chooses it:

* an explicit embedded Runge-Kutta pair with the first-same-as-last property (Tsit5,
  Dopri5: the last stage of an accepted step is the first of the next, so a step costs
  ``s - 1`` evaluations of the field);
* the error :math:`e = h \sum_i \hat b_i k_i` measured as diffrax's ``PIDController``
  does (``rms_norm`` of :math:`e / (a + r \max(|y_0|, |y_1|))` over every component of
  the state, the criteria's accumulators included), the step accepted when that is below
  1, and the next step :math:`h \cdot \mathrm{clip}(0.9\,\|e\|^{-1/(p+1)})` (an integral
  controller: factor at most 10 after an accepted step, at most 0.9 and at least 0.2
  after a rejected one; Hairer, Norsett & Wanner, *Solving ODEs I*, II.4), from a first
  step of 1 ms (the ``dt0`` of :func:`~biglide_jax.rollout`);
* the last step ends exactly at the horizon; a member that takes ``max_steps`` steps
  (accepted and rejected) without reaching it is flagged as the solver's failure.

The differences from diffrax are in where the work goes, not in the method: each lane
carries its own time and step (``(B,)`` rows), a rejected step costs its lane one
iteration while the others advance, and the loop ends when the last lane has stopped.
Vmapped, diffrax's solve lays the state out ``(B, n)`` and runs its controller, event
and bookkeeping per member (BENCHMARKS.md, log rows 46-47); here every kernel is a
vectorised loop over the lanes. A failure is checked after every accepted step (as the
fixed-step driver does) and located inside that step on the cubic Hermite interpolant of
its two ends, whose states and derivatives the loop keeps (:func:`locate_in_step`).

The results are not diffrax's bit for bit (the arithmetic is grouped differently, which
moves the step sequence by rounding); they are held to the same reference, the adaptive
solve at rtol 1e-10 (``tests/test_lanes.py``). Every operation is elementwise along the
batch, so a member's numbers do not depend on the other lanes of its call.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import ConfigError
from .._failure import FLAG_NONFINITE, FLAG_SOLVER
from .._rows import rows
from ._crossing import locate_in_step
from ._fixedstep import _Loop, _rk_combine, _rk_stages
from ._solver import SOLVERS, explicit_tableau, method_order

__all__ = ["ADAPTIVE_METHODS", "integrate_adaptive"]

# diffrax's PIDController defaults (an integral controller: pcoeff = dcoeff = 0).
_SAFETY, _FACTOR_MIN, _FACTOR_MAX = 0.9, 0.2, 10.0
_FIRST_STEP = 1e-3  # s, as rollout's dt0
# A step this far below the horizon's rounding cannot advance its lane's time.
_H_FLOOR = 1e-12


def _embedded(method):
    """``(a, b, b_error, c, needed stages)`` of an embedded pair with the first-same-as-last property."""
    tab = SOLVERS[method]().tableau
    a, b, c, need = explicit_tableau(method)
    b_err = [float(v) for v in np.asarray(tab.b_error)]
    fsal = (len(a) == len(b) - 1 and np.allclose(a[-1], b[:-1]) and b[-1] == 0.0
            and c[-1] == 1.0 and not need[-1])
    if not fsal or not any(b_err):
        raise ConfigError(f"method {method!r} has no first-same-as-last embedded pair; "
                          f"allowed: {', '.join(ADAPTIVE_METHODS)}")
    return a, b, b_err, c, need


ADAPTIVE_METHODS = ("tsit5", "dopri5")


def integrate_adaptive(plant, controller, gains, trajectory, x0, c0, flag0, method="tsit5",
                       rtol=1e-7, atol=1e-10, max_steps=20000):
    """The members of a batch (stacked, as for :func:`~._fixedstep.integrate_uniform`)
    from their start states ``(x0, c0, flag0)``, each with its own adaptive steps (module
    doc), float64; forward only. Returns a :class:`~biglide_jax.Rollout` of arrays with a
    leading batch axis."""
    if method not in ADAPTIVE_METHODS:
        raise ConfigError(f"unknown adaptive method {method!r} for the batch-last driver; "
                          f"allowed: {', '.join(ADAPTIVE_METHODS)}")
    a, b, b_err, c, need = _embedded(method)
    exponent = 1.0 / (method_order(method) + 1)
    lp = _Loop(plant, controller, gains, trajectory, x0, c0, None, None)
    coef, ftype = lp.coef, lp.ftype
    T = jnp.asarray(float(trajectory.horizon), ftype)
    Z0 = lp.Z0
    B = Z0.shape[1]
    f = lambda t, Z: lp.field(coef, t, Z)

    def step(t, h, Z, K1):
        """One step of the pair from ``(t, Z)`` (``K1 = f(t, Z)``): the candidate end, the
        field there (the next step's first stage) and the error estimate."""
        ks = _rk_stages(f, a, c, need, t, h, Z, first=K1)
        Z1 = _rk_combine(Z, h, b, ks)
        ks[-1] = f(t + h, Z1)
        return Z1, ks[-1], h * _rk_combine(0.0, 1.0, b_err, ks)

    def cond(carry):
        return jnp.any(carry["active"])

    def body(carry):
        t, h, Z, K1, active = carry["t"], carry["h"], carry["Z"], carry["K1"], carry["active"]
        h_try = jnp.minimum(h, T - t)
        last = h_try >= T - t
        Z1, K7, err = step(t, h_try, Z, K1)
        finite = jnp.all(jnp.isfinite(Z1), axis=0) & jnp.all(jnp.isfinite(err), axis=0)
        scale = atol + rtol * jnp.maximum(jnp.abs(Z), jnp.abs(jnp.where(finite[None, :], Z1, Z)))
        e = jnp.sqrt(jnp.mean(jnp.square(err / scale), axis=0))
        e = jnp.where(finite, e, jnp.inf)
        accept = active & (e < 1.0)
        inv = jnp.where(e > 0.0, 1.0 / e, jnp.inf)
        factor = jnp.clip(_SAFETY * inv ** exponent,
                          jnp.where(accept, 1.0, _FACTOR_MIN),
                          jnp.where(accept, _FACTOR_MAX, _SAFETY))
        factor = jnp.where(finite, factor, _FACTOR_MIN)
        t_new = jnp.where(accept, jnp.where(last, T, t + h_try), t)
        flags = carry["flags"]
        new_flags = jnp.where(accept, lp.flags_of(coef, Z1), flags)
        failed_now = accept & (new_flags != 0)
        steps = carry["steps"] + active.astype(jnp.int32)
        h_new = jnp.where(active, h_try * factor, h)
        stuck = active & ~accept & (h_new < _H_FLOOR * T)
        out_of_steps = active & ~failed_now & (t_new < T) & (steps >= max_steps)
        solver = carry["solver"] | stuck | out_of_steps
        keep = accept[None, :]
        return dict(
            t=t_new, h=h_new,
            Z=jnp.where(keep, Z1, Z), K1=jnp.where(keep, K7, K1),
            # the start of the last accepted step, for locating a crossing inside it
            Zs=jnp.where(keep, Z, carry["Zs"]), Ks=jnp.where(keep, K1, carry["Ks"]),
            hs=jnp.where(accept, h_try, carry["hs"]),
            flags=new_flags, solver=solver, steps=steps,
            active=active & ~failed_now & (t_new < T) & ~solver)

    K0 = f(jnp.zeros((B,), ftype), Z0)
    zero_b = jnp.zeros((B,), ftype)
    carry = dict(t=zero_b, h=jnp.full((B,), _FIRST_STEP, ftype), Z=Z0, K1=K0, Zs=Z0, Ks=K0,
                 hs=zero_b, flags=jnp.zeros((B,), jnp.int32), solver=jnp.zeros((B,), bool),
                 steps=jnp.zeros((B,), jnp.int32), active=jnp.ones((B,), bool))
    carry = jax.lax.while_loop(cond, body, carry)

    flags, t_end, ZT = carry["flags"], carry["t"], carry["Z"]
    crossed = (flags != 0) & ((flags & FLAG_NONFINITE) == 0)
    margin = lambda Z_: plant.margin(coef["plant"], rows(Z_)[:lp.n_x])

    def relocate(ZT, t_end):
        return locate_in_step(margin, carry["Zs"], carry["Ks"], ZT, carry["K1"], t_end,
                              carry["hs"], crossed)

    ZT, t_end = jax.lax.cond(jnp.any(crossed), relocate, lambda Z_, t_: (Z_, t_), ZT, t_end)
    # A located member reports the limit it reached first, as diffrax's solve does
    # (_closedloop._finish), not every limit past at the end of the step: a long step can
    # end past two (a low singularity and the stroke, 1 of 460 runs of a sweep chunk).
    Zs = carry["Zs"]
    located = crossed & (margin(Zs) > 0) & jnp.all(jnp.isfinite(Zs), axis=0)
    x_at = rows(ZT)[:lp.n_x]
    flags = jnp.where(located, plant.flags(coef["plant"], x_at)
                      | plant.nearest_limit(coef["plant"], x_at), flags)
    return lp.result(ZT, flags, t_end, flag0,
                     jnp.where(carry["solver"], FLAG_SOLVER, 0).astype(jnp.int32))
