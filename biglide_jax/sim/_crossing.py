r"""Where a rollout fails: the crossing of a failure limit inside the step that crossed it.

Both drivers stop a member at the end of the step after which it is past a limit (the
plant's ``margin`` below zero) and then locate the crossing inside that step: they
recover the step's start by integrating back (:func:`step_back`, the Runge-Kutta method
of a tableau with a negative step), and bisect the step's cubic Hermite interpolant
(:func:`hermite`) for the zero of the margin (:func:`bisect_crossing`). The position
found is piecewise constant in the parameters at a fixed bracket, so no derivative flows
through the search.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._solver import RK4_TABLEAU

def hermite(Z0, f0, Z1, f1, h, theta):
    """The cubic Hermite interpolant of a step of size ``h`` at ``theta`` in [0, 1] (error
    O(h^4), the order of the stage solutions; Hairer, Norsett & Wanner, *Solving ODEs I*,
    II.6)."""
    t2 = theta * theta
    t3 = t2 * theta
    return ((2.0 * t3 - 3.0 * t2 + 1.0) * Z0 + ((t3 - 2.0 * t2 + theta) * h) * f0
            + (3.0 * t2 - 2.0 * t3) * Z1 + ((t3 - t2) * h) * f1)


_BISECTIONS = 48  # halvings of the step: 2 ms / 2^48 is far below any tolerance


def step_back(field, tableau, t1, h, Z1):
    """One step of the Runge-Kutta method from ``(t1, Z1)`` back to ``t1 - h``, and the
    field at both ends: ``(Z0, f(t0, Z0), f(t1, Z1))``.

    The stages and the final evaluation run in one loop around a single copy of the field
    (a cold path: a second unrolled copy of the step would double the compilation)."""
    a, b, c, _ = tableau
    s = len(b)
    A = np.zeros((s + 1, s))
    for i in range(1, s):
        A[i, :i] = a[i - 1]
    A[s] = b  # the last evaluation is at the step's end, Z0
    C = np.array(c + [1.0])
    A, C = jnp.asarray(A, Z1.dtype), jnp.asarray(C, Z1.dtype)

    def stage(i, K):
        zi = Z1 - h * jnp.tensordot(A[i], K[:s], axes=1)
        return K.at[i].set(field(t1 - C[i] * h, zi))

    K = jax.lax.fori_loop(0, s + 1, stage, jnp.zeros((s + 1,) + Z1.shape, Z1.dtype))
    return Z1 - h * jnp.tensordot(A[s], K[:s], axes=1), K[s], K[0]


def bisect_crossing(margin, at, like):
    """The smallest ``theta`` in (0, 1] (to 2^-48) with ``margin(at(theta)) <= 0``, given
    ``margin(at(0)) > 0``; ``like`` gives the shape (one value per member)."""
    def halve(_, bracket):
        lo, hi = bracket
        mid = 0.5 * (lo + hi)
        inside = margin(at(mid)) > 0
        return jnp.where(inside, mid, lo), jnp.where(inside, hi, mid)

    bracket = jax.lax.stop_gradient((jnp.zeros_like(like), jnp.ones_like(like)))
    return jax.lax.stop_gradient(jax.lax.fori_loop(0, _BISECTIONS, halve, bracket)[1])


def locate_in_step(margin, Z0, f0, Z1, f1, t1, h, crossed):
    """The state and time where each ``crossed`` member's margin reached zero inside the
    step of size ``h`` (one per member) from ``Z0`` to ``Z1`` that ended at ``t1``
    (``f0``, ``f1``: the field at its ends; batch-last states): bisection on the step's
    cubic Hermite interpolant, the state (criteria included) taken there, on the failed
    side of the limit. A member whose step start is not inside the limits (a stiff
    blow-up) keeps the step's end. Returns ``(state, time, located)``, ``located`` the
    members whose crossing was found."""
    def at(theta):
        return hermite(Z0, f0, Z1, f1, h, theta)

    ok = crossed & (margin(Z0) > 0) & jnp.all(jnp.isfinite(Z0), axis=0)
    hi = bisect_crossing(margin, at, t1)
    return jnp.where(ok[None, :], at(hi), Z1), jnp.where(ok, t1 - h + hi * h, t1), ok


def rk4_tableau():
    """Classic RK4 as ``(a, b, c, needed)`` Python floats, for :func:`step_back`."""
    a = [[float(v) for v in np.asarray(row)] for row in RK4_TABLEAU.a_lower]
    return a, [float(v) for v in RK4_TABLEAU.b_sol], [0.0] + [float(v) for v in RK4_TABLEAU.c], [True] * 4
