r"""Geometry and velocity kinematics of the Biglide (paper eqs. 1-9, corrected).

Two carts at :math:`q = (q_1, q_2)` on the x axis, struts of length :math:`a` to the end
effector :math:`P = (x, y)`, :math:`y > 0`, working mode :math:`q_1 < x < q_2`, and
:math:`C(y) = \sqrt{a^2 - y^2}`:

.. math::

    q = \mathrm{IGM}(P) = (x - C, x + C), \qquad
    P = \mathrm{DGM}(q) = \Big(\tfrac{q_1 + q_2}{2}, \sqrt{a^2 - (\tfrac{q_2 - q_1}{2})^2}\Big),

    \dot q = J \dot P, \quad J = \begin{pmatrix} 1 & y/C \\ 1 & -y/C \end{pmatrix}, \qquad
    \Gamma = J^{-T} F .

Singularities: low at :math:`y = 0` (struts aligned), high at :math:`y = a` (struts
superposed, :math:`C = 0`). Inside jitted code these functions never produce NaN: they
clip to a tiny distance from the singularity, and :func:`pose_flags` says where the pose
is; outside jit, :func:`check_pose` raises :class:`WorkspaceError`.

The ``*_rows`` functions and :func:`strut` are the core, on components of any batch shape
(``biglide_jax._rows``); the others take and return user-layout arrays ``(..., 2)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import WorkspaceError
from .._failure import FLAG_HIGH, FLAG_LOW, FLAG_STROKE
from .._rows import pair, unpair

# Distance (m) from a singularity under which the formulas are clipped; far below any
# failure margin, so clipping only ever affects states already flagged as failed.
_TINY = 1e-9


# ------------------------------------------------------------------ rows (the core)
def strut(a2, y):
    """``(C, 1/C, 1/y)`` at height ``y`` for struts of squared length ``a2``, clipped away
    from both singularities. ``C = r / sqrt(r)`` from one ``rsqrt`` (cheaper than a square
    root and a division, and exact to rounding)."""
    r = jnp.maximum(a2 - y * y, _TINY * _TINY)
    iC = jax.lax.rsqrt(r)
    return r * iC, iC, 1.0 / jnp.maximum(y, _TINY)


def igm_rows(C, x):
    """q = (x - C, x + C)."""
    return x - C, x + C


def dgm_rows(a2, q1, q2):
    """P = ((q1 + q2) / 2, sqrt(a^2 - ((q2 - q1) / 2)^2)), working mode y > 0."""
    half = 0.5 * (q2 - q1)
    return 0.5 * (q1 + q2), jnp.sqrt(jnp.maximum(a2 - half * half, _TINY * _TINY))


def joint_velocity_rows(y, iC, dx, dy):
    """dq = J dP = (dx + (y/C) dy, dx - (y/C) dy)."""
    r = y * iC
    return dx + r * dy, dx - r * dy


def operational_velocity_rows(C, iy, dq1, dq2):
    """dP = J^-1 dq = ((dq1 + dq2)/2, (dq1 - dq2) C/(2y))."""
    s = 0.5 * C * iy
    return 0.5 * (dq1 + dq2), s * (dq1 - dq2)


def joint_force_rows(C, iy, F):
    """Gamma = J^-T F = (F_x/2 + F_y C/(2y), F_x/2 - F_y C/(2y))."""
    s = 0.5 * C * iy
    return 0.5 * F[0] + s * F[1], 0.5 * F[0] - s * F[1]


def operational_force_rows(y, iC, G):
    """F = J^T Gamma = (G_1 + G_2, (y/C)(G_1 - G_2))."""
    return G[0] + G[1], y * iC * (G[0] - G[1])


def pose_flags_rows(y, q, y_min, y_top, stroke):
    """Integer flags (0: fine) of a pose of height ``y`` with carts at ``q``."""
    bad_y = ~jnp.isfinite(y)
    low = (y <= y_min) | bad_y
    high = (y >= y_top) | bad_y
    out = (jnp.abs(q[0]) > stroke) | (jnp.abs(q[1]) > stroke)
    return (FLAG_LOW * low + FLAG_HIGH * high + FLAG_STROKE * out).astype(jnp.int32)


# ------------------------------------------------------------------ user layout (..., 2)
def strut_c(params, y):
    """C(y) = sqrt(a^2 - y^2), clipped away from the high singularity (and its gradient finite)."""
    return strut(params.a**2, jnp.asarray(y, dtype=float))[0]


def _geometry(params, P):
    x, y = pair(jnp.asarray(P, dtype=float))
    return x, y, strut(params.a**2, y)


def igm(params, P):
    """Inverse geometric model: the cart positions q of the pose P."""
    x, _, (C, _, _) = _geometry(params, P)
    return unpair(*igm_rows(C, x))


def dgm(params, q):
    """Direct geometric model: the pose P of the cart positions q (working mode y > 0)."""
    return unpair(*dgm_rows(params.a**2, *pair(jnp.asarray(q, dtype=float))))


def jacobian(params, P):
    """J with dq = J dP: [[1, y/C], [1, -y/C]]."""
    _, y, (_, iC, _) = _geometry(params, P)
    r = y * iC
    one = jnp.ones_like(y)
    return jnp.stack([jnp.stack([one, r], -1), jnp.stack([one, -r], -1)], -2)


def jacobian_inv(params, P):
    """J^-1 with dP = J^-1 dq: [[1/2, 1/2], [C/(2y), -C/(2y)]]."""
    _, y, (C, _, iy) = _geometry(params, P)
    s = 0.5 * C * iy
    half = 0.5 * jnp.ones_like(y)
    return jnp.stack([jnp.stack([half, half], -1), jnp.stack([s, -s], -1)], -2)


def joint_velocity(params, P, dP):
    """dq = J(P) dP, in closed form."""
    _, y, (_, iC, _) = _geometry(params, P)
    return unpair(*joint_velocity_rows(y, iC, *pair(jnp.asarray(dP, dtype=float))))


def operational_velocity(params, P, dq):
    """dP = J(P)^-1 dq, in closed form: dx = (dq1 + dq2)/2, dy = (dq1 - dq2) C/(2y)."""
    _, _, (C, _, iy) = _geometry(params, P)
    return unpair(*operational_velocity_rows(C, iy, *pair(jnp.asarray(dq, dtype=float))))


def joint_force(params, P, F):
    """Actuator forces Gamma = J^-T F that produce the operational force F at pose P."""
    _, _, (C, _, iy) = _geometry(params, P)
    return unpair(*joint_force_rows(C, iy, pair(jnp.asarray(F, dtype=float))))


def operational_force(params, P, Gamma):
    """F = J^T Gamma, the operational force of actuator forces Gamma."""
    _, y, (_, iC, _) = _geometry(params, P)
    return unpair(*operational_force_rows(y, iC, pair(jnp.asarray(Gamma, dtype=float))))


def singularity_distances(params, P):
    """(distance to the low singularity y = 0, distance to the high one y = a), in metres."""
    y = jnp.asarray(P)[..., 1]
    return y, params.a - y


def pose_flags(params, P, q=None):
    """Integer flags (0: fine) of a pose, usable inside jit; ``q`` defaults to IGM(P)."""
    P = jnp.asarray(P, dtype=float)
    q = igm(params, P) if q is None else jnp.asarray(q)
    return pose_flags_rows(P[..., 1], pair(q), params.y_min, params.a - params.y_margin,
                           params.stroke)


def check_pose(params, P, what: str = "pose", *, x_limit: bool = False):
    """Outside jit: raise :class:`WorkspaceError` if P is at or beyond a singularity margin.

    ``x_limit`` also enforces |x| <= x_max, the workspace a reference may use.
    """
    P = np.asarray(P, dtype=float)
    if P.shape != (2,) or not np.all(np.isfinite(P)):
        raise WorkspaceError(f"{what} {P.tolist()} must be two finite numbers (x, y) in metres")
    x, y = (float(v) for v in P)
    a, y_min, y_top = float(params.a), float(params.y_min), float(params.a - params.y_margin)
    if y <= y_min:
        raise WorkspaceError(
            f"{what} ({x:g}, {y:g}) is outside the workspace: y = {y:g} m is at or below the "
            f"low-singularity margin y_min = {y_min:g} m (allowed: {y_min:g} < y < {y_top:g})"
        )
    if y >= y_top:
        raise WorkspaceError(
            f"{what} ({x:g}, {y:g}) is outside the workspace: y = {y:g} m is at or above the "
            f"high-singularity margin a - y_margin = {y_top:g} m (a = {a:g}; allowed: "
            f"{y_min:g} < y < {y_top:g})"
        )
    if x_limit and abs(x) > float(params.x_max):
        raise WorkspaceError(
            f"{what} ({x:g}, {y:g}) is outside the workspace: |x| = {abs(x):g} m exceeds "
            f"x_max = {float(params.x_max):g} m"
        )
    q = np.asarray(igm(params, jnp.asarray(P)))
    if np.any(np.abs(q) > float(params.stroke)):
        raise WorkspaceError(
            f"{what} ({x:g}, {y:g}) puts the carts at q = {q.round(4).tolist()} m, outside the "
            f"stroke |q| <= {float(params.stroke):g} m"
        )
    return P
