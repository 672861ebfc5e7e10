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
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._errors import WorkspaceError

# Distance (m) from a singularity under which the formulas are clipped; far below any
# failure margin, so clipping only ever affects states already flagged as failed.
_TINY = 1e-9


def strut_c(params, y):
    """C(y) = sqrt(a^2 - y^2), clipped away from the high singularity (and its gradient finite)."""
    r = params.a**2 - y**2
    safe = jnp.maximum(r, _TINY**2)
    return jnp.sqrt(safe)


def _safe_y(y):
    return jnp.maximum(y, _TINY)


def igm(params, P):
    """Inverse geometric model: the cart positions q of the pose P."""
    P = jnp.asarray(P)
    c = strut_c(params, P[..., 1])
    return jnp.stack([P[..., 0] - c, P[..., 0] + c], axis=-1)


def dgm(params, q):
    """Direct geometric model: the pose P of the cart positions q (working mode y > 0)."""
    q = jnp.asarray(q)
    half = 0.5 * (q[..., 1] - q[..., 0])
    y = jnp.sqrt(jnp.maximum(params.a**2 - half**2, _TINY**2))
    return jnp.stack([0.5 * (q[..., 0] + q[..., 1]), y], axis=-1)


def jacobian(params, P):
    """J with dq = J dP: [[1, y/C], [1, -y/C]]."""
    y = P[..., 1]
    r = y / strut_c(params, y)
    one = jnp.ones_like(y)
    return jnp.stack([jnp.stack([one, r], -1), jnp.stack([one, -r], -1)], -2)


def jacobian_inv(params, P):
    """J^-1 with dP = J^-1 dq: [[1/2, 1/2], [C/(2y), -C/(2y)]]."""
    y = P[..., 1]
    s = strut_c(params, y) / (2.0 * _safe_y(y))
    half = 0.5 * jnp.ones_like(y)
    return jnp.stack([jnp.stack([half, half], -1), jnp.stack([s, -s], -1)], -2)


def joint_velocity(params, P, dP):
    """dq = J(P) dP, in closed form."""
    r = P[..., 1] / strut_c(params, P[..., 1])
    return jnp.stack([dP[..., 0] + r * dP[..., 1], dP[..., 0] - r * dP[..., 1]], -1)


def operational_velocity(params, P, dq):
    """dP = J(P)^-1 dq, in closed form: dx = (dq1 + dq2)/2, dy = (dq1 - dq2) C/(2y)."""
    s = strut_c(params, P[..., 1]) / (2.0 * _safe_y(P[..., 1]))
    return jnp.stack([0.5 * (dq[..., 0] + dq[..., 1]), s * (dq[..., 0] - dq[..., 1])], -1)


def joint_force(params, P, F):
    """Actuator forces Gamma = J^-T F that produce the operational force F at pose P."""
    s = strut_c(params, P[..., 1]) / (2.0 * _safe_y(P[..., 1]))
    return jnp.stack([0.5 * F[..., 0] + s * F[..., 1], 0.5 * F[..., 0] - s * F[..., 1]], -1)


def operational_force(params, P, Gamma):
    """F = J^T Gamma, the operational force of actuator forces Gamma."""
    r = P[..., 1] / strut_c(params, P[..., 1])
    return jnp.stack([Gamma[..., 0] + Gamma[..., 1], r * (Gamma[..., 0] - Gamma[..., 1])], -1)


def singularity_distances(params, P):
    """(distance to the low singularity y = 0, distance to the high one y = a), in metres."""
    y = jnp.asarray(P)[..., 1]
    return y, params.a - y


# Bits of the pose flags (and of the failure codes of a rollout).
FLAG_LOW = 1  # y <= y_min: at or past the low singularity margin
FLAG_HIGH = 2  # y >= a - y_margin: at or past the high singularity margin
FLAG_STROKE = 4  # an actuator outside |q| <= stroke


def pose_flags(params, P, q=None):
    """Integer flags (0: fine) of a pose, usable inside jit; ``q`` defaults to IGM(P)."""
    P = jnp.asarray(P)
    y = P[..., 1]
    q = igm(params, P) if q is None else q
    low = (y <= params.y_min) | ~jnp.isfinite(y)
    high = (y >= params.a - params.y_margin) | ~jnp.isfinite(y)
    out = jnp.any(jnp.abs(q) > params.stroke, axis=-1)
    return (FLAG_LOW * low + FLAG_HIGH * high + FLAG_STROKE * out).astype(jnp.int32)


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
