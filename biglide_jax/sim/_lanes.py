r"""Adaptive steps on the batch-last layout: every member its own step size.

:func:`integrate_adaptive` integrates a batch of closed loops from their start states,
as the fixed-step driver (:mod:`._fixedstep`) does, on the same packed ``(n, B)`` state
and the same field (``ClosedLoop.field`` through :class:`~._fixedstep._Loop`), with the
step of each member (lane) chosen as diffrax's adaptive solve chooses it, but for the
controller's exponent:

* an explicit embedded Runge-Kutta pair with the first-same-as-last property (Tsit5,
  Dopri5: the last stage of an accepted step is the first of the next, so a step costs
  ``s - 1`` evaluations of the field);
* the error :math:`e = h \sum_i \hat b_i k_i` measured as diffrax's ``PIDController``
  does (``rms_norm`` of :math:`e / (a + r \max(|y_0|, |y_1|))` over every component of
  the state, the criteria's accumulators included), the step accepted when that is below
  1, and the next step :math:`h \cdot \mathrm{clip}(0.9\,\|e\|^{-1/(p+1)})` (an integral
  controller: factor at most 10 after an accepted step, at most 0.9 and at least 0.2
  after a rejected one; Hairer, Norsett & Wanner, *Solving ODEs I*, II.4). diffrax's
  exponent is :math:`1/p` (its ``error_order``); on the fallback runs of a sweep chunk
  (415 runs at rtol 1e-9) both take the same steps (median 4,108 with ours, 4,142 with
  diffrax's: BENCHMARKS.md, log row 76). The first step is 1 ms (the ``dt0`` of
  :func:`~biglide_jax.rollout`);
* the last step ends exactly at the horizon; a member that takes ``max_steps`` steps
  (accepted and rejected) without reaching it is flagged as the solver's failure.

The differences from diffrax are in where the work goes, not in the method: each lane
carries its own time and step (``(L,)`` rows), a rejected step costs its lane one
iteration while the others advance, and the members wait in a **queue**: a call of
``N`` members runs on ``L <= N`` lanes, and once an eighth of the lanes have stopped each
of them records its member's result and takes the next member (its plant, gains,
reference and start state gathered, its constants prepared, its first stage evaluated),
so the lanes stay busy until the queue is empty. The fallback's runs take from 1,000 to
4,700 steps; without the queue a call of 64 ran until its slowest had stopped and kept
60 % of its lane-steps busy (BENCHMARKS.md, log row 75). Every member goes through the
same refill, from the first (every lane starts empty), so the same compiled arithmetic
computes every member.
Vmapped, diffrax's solve lays the state out ``(B, n)`` and runs its controller, event
and bookkeeping per member (BENCHMARKS.md, log rows 46-47); here every kernel is a
vectorised loop over the lanes. A failure is checked after every accepted step (as the
fixed-step driver does) and located inside that step on the cubic Hermite interpolant of
its two ends, whose states and derivatives the loop keeps (:func:`locate_in_step`).

The results are not diffrax's bit for bit (the arithmetic is grouped differently, which
moves the step sequence by rounding); they are held to the same reference, the adaptive
solve at rtol 1e-10 (``tests/test_lanes.py``). Every operation is elementwise along the
batch, and a stopped lane is frozen until it is refilled, so a member's numbers do not
depend on the other members of its call, its lane or when it left the queue, in calls of
a multiple of 8 lanes, as the engine makes them (in a call of 6, XLA's CPU code rounds
lanes 4 and 5 differently: log row 76).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import ConfigError
from .._failure import FLAG_NONFINITE, FLAG_SOLVER
from .._rows import rows
from ._crossing import locate_in_step
from ._fixedstep import _Loop, _rk_combine, _rk_stages, rollout_of
from ._solver import SOLVERS, explicit_tableau, method_order

__all__ = ["ADAPTIVE_METHODS", "integrate_adaptive"]

# diffrax's PIDController defaults (an integral controller: pcoeff = dcoeff = 0;
# its exponent 1/p, ours 1/(p+1): module doc).
_SAFETY, _FACTOR_MIN, _FACTOR_MAX = 0.9, 0.2, 10.0
_FIRST_STEP = 1e-3  # s, as rollout's dt0
# A step this far below the horizon's rounding cannot advance its lane's time.
_H_FLOOR = 1e-12
# Lanes are refilled once this share of them has stopped (or none runs any more): each
# refill locates, records and loads for all its lanes at once. On a sweep chunk's 415
# fallback runs, queues of 256 on 64 lanes against calls of 64 without a queue, 6 rounds
# interleaved (/work/exp15/qtest3.py): CPU time 1.87-2.61 s (best-median) against
# 2.47-3.06 s. A refill at every stop was no faster than calls without a queue (qtest.py):
# a refill's fixed work (the location's bisection, the gathers) cost what the idle lanes had.
_REFILL_AT = 0.125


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


def _take(tree, m):
    """Members ``m`` of stacked pytrees (every array leaf with a leading member axis)."""
    return jax.tree.map(lambda v: v[m] if eqx.is_array(v) else v, tree)


def _select(mask, new, old, batch_last):
    """``new`` where ``mask`` (one per lane), else ``old``, leaf by leaf: member pytrees
    have the lane axis first, prepared constants last (or none: a constant of every
    member alike, kept)."""
    def one(n, o):
        if not eqx.is_array(o) or o.ndim == 0:
            return o
        if batch_last:
            return jnp.where(mask, n, o)
        return jnp.where(mask.reshape(mask.shape + (1,) * (o.ndim - 1)), n, o)
    return jax.tree.map(one, new, old)


# The step's norms over the state's rows are sums of its rows, written out, not
# reductions along axis 0: XLA's CPU code reduced each lane's column in a loop of its
# own and recomputed the fused producers (the error estimate, the candidate's finiteness)
# for every row, a quadratic fusion that took more time than the six evaluations of the
# field (at 256 lanes, with the refill's test below, 60 against 139-166 us an iteration;
# BENCHMARKS.md, log row 91).
def _rms_columns(X):
    """The root mean square of each column of the batch-last ``X``, row by row."""
    rs = rows(X)
    acc = rs[0] * rs[0]
    for r in rs[1:]:
        acc = acc + r * r
    return jnp.sqrt(acc / len(rs))


def _finite_columns(*Xs):
    """Whether every entry of each column of the batch-last arrays ``Xs`` is finite."""
    ok = None
    for X in Xs:
        for r in rows(X):
            ok = jnp.isfinite(r) if ok is None else ok & jnp.isfinite(r)
    return ok


def integrate_adaptive(plant, controller, gains, trajectory, x0, c0, flag0, count=None,
                       method="tsit5", rtol=1e-7, atol=1e-10, max_steps=20000, lanes=None):
    """The first ``count`` (default: all; may be traced) of ``N`` stacked members (as for
    :func:`~._fixedstep.integrate_uniform`) from their start states ``(x0, c0, flag0)``,
    each with its own adaptive steps (module doc), on ``lanes`` lanes (default ``N``):
    a lane whose member has stopped takes the next one, so a call keeps its lanes busy
    until the queue is empty. Float64; forward only. Returns a
    :class:`~biglide_jax.Rollout` of ``N`` members (those past ``count`` are zeros)."""
    if method not in ADAPTIVE_METHODS:
        raise ConfigError(f"unknown adaptive method {method!r} for the batch-last driver; "
                          f"allowed: {', '.join(ADAPTIVE_METHODS)}")
    a, b, b_err, c, need = _embedded(method)
    exponent = 1.0 / (method_order(method) + 1)
    N = int(x0.shape[0])
    L = N if lanes is None else min(int(lanes), N)
    count = jnp.asarray(N if count is None else count, jnp.int32)
    queue = dict(plant=plant, gains=gains, trajectory=trajectory, x0=x0, c0=c0)
    T = float(trajectory.horizon)

    def loop_of(lane):
        return _Loop(lane["plant"], controller, lane["gains"], lane["trajectory"], lane["x0"],
                     lane["c0"], None, None)

    def field(lane, coef):
        lp = loop_of(lane)  # (its own constants and start state, unused here, are dropped)
        return lambda t, Z: lp.field(coef, t, Z)

    def step(f, t, h, Z, K1):
        """One step of the pair from ``(t, Z)`` (``K1 = f(t, Z)``): the candidate end, the
        field there (the next step's first stage) and the error estimate."""
        ks = _rk_stages(f, a, c, need, t, h, Z, first=K1)
        Z1 = _rk_combine(Z, h, b, ks)
        ks[-1] = f(t + h, Z1)
        return Z1, ks[-1], h * _rk_combine(0.0, 1.0, b_err, ks)

    def advance(s):
        t, h, Z, K1, active = s["t"], s["h"], s["Z"], s["K1"], s["active"]
        lp = loop_of(s["lane"])
        h_try = jnp.minimum(h, T - t)
        last = h_try >= T - t
        Z1, K7, err = step(field(s["lane"], s["coef"]), t, h_try, Z, K1)
        finite = _finite_columns(Z1, err)
        # (a non-finite candidate's norm is replaced by inf just below, so its scale need
        # not be guarded)
        e = jnp.where(finite, _rms_columns(err / (atol + rtol * jnp.maximum(jnp.abs(Z), jnp.abs(Z1)))),
                      jnp.inf)
        accept = active & (e < 1.0)
        inv = jnp.where(e > 0.0, 1.0 / e, jnp.inf)
        factor = jnp.clip(_SAFETY * inv ** exponent,
                          jnp.where(accept, 1.0, _FACTOR_MIN),
                          jnp.where(accept, _FACTOR_MAX, _SAFETY))
        factor = jnp.where(finite, factor, _FACTOR_MIN)
        t_new = jnp.where(accept, jnp.where(last, T, t + h_try), t)
        new_flags = jnp.where(accept, lp.flags_of(s["coef"], Z1), s["flags"])
        failed_now = accept & (new_flags != 0)
        steps = s["steps"] + active.astype(jnp.int32)
        h_new = jnp.where(active, h_try * factor, h)
        stuck = active & ~accept & (h_new < _H_FLOOR * T)
        out_of_steps = active & ~failed_now & (t_new < T) & (steps >= max_steps)
        solver = s["solver"] | stuck | out_of_steps
        still = active & ~failed_now & (t_new < T) & ~solver
        keep = accept[None, :]
        return dict(s, t=t_new, h=h_new,
                    Z=jnp.where(keep, Z1, Z), K1=jnp.where(keep, K7, K1),
                    # the start of the last accepted step, for locating a crossing in it
                    Zs=jnp.where(keep, Z, s["Zs"]), Ks=jnp.where(keep, K1, s["Ks"]),
                    hs=jnp.where(accept, h_try, s["hs"]),
                    flags=new_flags, solver=solver, steps=steps,
                    active=still, done=s["done"] | (active & ~still))

    def refill(s):
        """Record the lanes whose member stopped (its failure located in its last step) and
        give each the next member of the queue."""
        lane, coef, done, m = s["lane"], s["coef"], s["done"], s["member"]
        lp = loop_of(lane)
        flags, Z, t = s["flags"], s["Z"], s["t"]
        crossed = done & (flags != 0) & ((flags & FLAG_NONFINITE) == 0)
        margin = lambda Z_: lane["plant"].margin(coef["plant"], rows(Z_)[:lp.n_x])
        ZT, tT, located = jax.lax.cond(
            jnp.any(crossed),
            lambda: locate_in_step(margin, s["Zs"], s["Ks"], Z, s["K1"], t, s["hs"], crossed),
            lambda: (Z, t, jnp.zeros_like(crossed)))
        # A located member reports the limit it reached first (the bits of the located
        # state and its nearest limit), as diffrax's solve does (_closedloop._finish), not
        # every limit past at the end of the step: a long step can end past two (a low
        # singularity and the stroke, 1 of 460 runs of a sweep chunk).
        nearest = lane["plant"].nearest_limit(coef["plant"], rows(ZT)[:lp.n_x])
        flags = (jnp.where(located, nearest, flags) | lp.flags_of(coef, ZT)
                 | jnp.where(s["solver"], FLAG_SOLVER, 0)).astype(jnp.int32)
        slot = jnp.where(done & (m < N), m, N)  # N: the slot of no member
        out = dict(Z=s["out"]["Z"].at[:, slot].set(ZT), flags=s["out"]["flags"].at[slot].set(flags),
                   t=s["out"]["t"].at[slot].set(tT))

        nxt = (s["next"] + jnp.cumsum(done.astype(jnp.int32)) - 1).astype(jnp.int32)
        load = done & (nxt < count)
        new_lane = _take(queue, jnp.minimum(nxt, N - 1))
        lane = _select(load, new_lane, lane, batch_last=False)
        lp_new = loop_of(lane)
        coef = _select(load, lp_new.coef, coef, batch_last=True)
        Z = jnp.where(load[None, :], lp_new.Z0, Z)
        K1 = jnp.where(load[None, :], lp_new.field(coef, jnp.zeros((L,), Z.dtype), Z), s["K1"])
        zero = jnp.zeros((L,), Z.dtype)
        return dict(
            s, lane=lane, coef=coef, member=jnp.where(done, jnp.where(load, nxt, N), m),
            next=(s["next"] + jnp.sum(load.astype(jnp.int32))).astype(jnp.int32), out=out,
            t=jnp.where(load, zero, t), h=jnp.where(load, _FIRST_STEP, s["h"]), Z=Z, K1=K1,
            Zs=jnp.where(load[None, :], Z, s["Zs"]), Ks=jnp.where(load[None, :], K1, s["Ks"]),
            hs=jnp.where(load, zero, s["hs"]), flags=jnp.where(load, 0, flags),
            solver=s["solver"] & ~load, steps=jnp.where(load, 0, s["steps"]),
            active=s["active"] | load, done=jnp.zeros((L,), bool))

    def due(s):
        stopped = jnp.sum(s["done"].astype(jnp.int32))
        return (stopped >= _REFILL_AT * L) | ((stopped > 0) & ~jnp.any(s["active"]))

    def cond(s):
        return jnp.any(s["active"] | s["done"])

    def body(s):
        # The steps between two refills run in a loop of their own: a conditional refill
        # tested at every step cost about a quarter of a step even where it did nothing
        # (130 against 166 us an iteration at 256 lanes; log row 91).
        s = advance(jax.lax.cond(due(s), refill, lambda s_: s_, s))
        return jax.lax.while_loop(lambda s_: ~due(s_) & cond(s_), advance, s)

    # Every lane starts stopped, with no member: the first iteration gives each its first
    # member through the same code as every later one (the same compiled arithmetic for
    # every member, bit for bit).
    lane = _take(queue, jnp.zeros((L,), jnp.int32))
    lp0 = loop_of(lane)
    Z0 = lp0.Z0
    zero = jnp.zeros((L,), Z0.dtype)
    s = dict(lane=lane, coef=lp0.coef, member=jnp.full((L,), N, jnp.int32),
             next=jnp.asarray(0, jnp.int32),
             out=dict(Z=jnp.zeros((Z0.shape[0], N + 1), Z0.dtype),
                      flags=jnp.zeros((N + 1,), jnp.int32), t=jnp.zeros((N + 1,), Z0.dtype)),
             t=zero, h=zero, Z=Z0, K1=Z0, Zs=Z0, Ks=Z0, hs=zero,
             flags=jnp.zeros((L,), jnp.int32), solver=jnp.zeros((L,), bool),
             steps=jnp.zeros((L,), jnp.int32), active=jnp.zeros((L,), bool),
             done=jnp.ones((L,), bool))
    s = jax.lax.while_loop(cond, body, s)

    return rollout_of(x0, c0.shape[-1], s["out"]["Z"][:, :N], flag0 | s["out"]["flags"][:N],
                      s["out"]["t"][:N])
