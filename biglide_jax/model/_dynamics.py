r"""Rigid dynamics of the Biglide in operational space (paper eqs. 10-13, corrected).

.. math::

    \Gamma = M(P)\,\ddot P + N(P, \dot P),

with :math:`\lambda_i = ms_i / a`, :math:`J_t = J_1 + J_2`, :math:`C = \sqrt{a^2 - y^2}`:

.. math::

    M = \begin{pmatrix} m_1 + \tfrac{1}{2}(m - \lambda_1 + \lambda_2) & f_1 \\
                        m_2 + \tfrac{1}{2}(m - \lambda_2 + \lambda_1) & f_2 \end{pmatrix},
    \quad f_1 = \frac{(2m_1 - 3\lambda_1 - \lambda_2) y^2 + m C^2 + J_t}{2 C y},
    \quad f_2 = -\frac{(2m_2 - 3\lambda_2 - \lambda_1) y^2 + m C^2 + J_t}{2 C y},

    N = (c_1 + p, c_2 - p), \quad
    c_1 = \frac{[(2m_1 - 3\lambda_1 - \lambda_2) a^2 + J_t]\,\dot y^2}{2 C^3}, \quad
    c_2 = -\frac{[(2m_2 - 3\lambda_2 - \lambda_1) a^2 + J_t]\,\dot y^2}{2 C^3}, \quad
    p = \frac{(m + \lambda_1 + \lambda_2) g C}{2 y}.

This is :math:`J^{-T}` times the Lagrange equations of the mechanism (MODEL.md); the tests
check it against automatic differentiation of an independently written Lagrangian. The
same formulas give the elastic plant's linkage with :math:`m_i - m_a` in place of
:math:`m_i` and :math:`m + \Delta m` in place of :math:`m`.

``M`` is not symmetric: :math:`J^T M` is the symmetric operational-space inertia.

The mass numbers of one use of the model are computed once (:func:`linkage`); the
``*_rows`` functions are the core, on components of any batch shape
(``biglide_jax._rows``), and the others take and return user-layout arrays ``(..., 2)``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from .._rows import pair, unpair
from ._kinematics import _TINY, jacobian, jacobian_inv, strut


class Linkage(NamedTuple):
    """The constants of one use of the model (nominal, with payload, or the elastic
    plant's linkage), computed once per rollout rather than at every evaluation."""

    a2: Any
    m: Any
    jt: Any
    k1: Any  # 2 m_1 - 3 lambda_1 - lambda_2
    k2: Any  # 2 m_2 - 3 lambda_2 - lambda_1
    m11: Any
    m21: Any
    pg: Any  # (m + lambda_1 + lambda_2) g / 2
    c1: Any  # (k1 a^2 + J_t) / 2
    c2: Any  # -(k2 a^2 + J_t) / 2


def linkage(params, dm=0.0, *, without_actuators=False) -> Linkage:
    """The model's constants with platform mass ``m + dm``; ``without_actuators`` uses
    ``m_i - m_a`` (the elastic plant's linkage, its actuators being separate bodies)."""
    off = params.m_a if without_actuators else 0.0
    m, m1, m2 = params.m + dm, params.m1 - off, params.m2 - off
    lam1, lam2 = params.ms1 / params.a, params.ms2 / params.a
    jt = params.J1 + params.J2
    k1 = 2.0 * m1 - 3.0 * lam1 - lam2
    k2 = 2.0 * m2 - 3.0 * lam2 - lam1
    a2 = params.a * params.a
    return Linkage(a2=a2, m=m, jt=jt, k1=k1, k2=k2, m11=m1 + 0.5 * (m - lam1 + lam2),
                   m21=m2 + 0.5 * (m - lam2 + lam1), pg=0.5 * (m + lam1 + lam2) * params.g,
                   c1=0.5 * (k1 * a2 + jt), c2=-0.5 * (k2 * a2 + jt))


# ------------------------------------------------------------------ rows (the core)
def mass_and_forces(L: Linkage, y, dy, geometry):
    """``(M as (m11, m12, m21, m22), N as (n1, n2))`` at height ``y`` with vertical speed
    ``dy``; ``geometry`` is ``strut(L.a2, y)`` (shared with the kinematics of the caller)."""
    C, iC, iy = geometry
    mc2 = L.m * C * C + L.jt
    inv = 0.5 * iC * iy
    f1 = (L.k1 * y * y + mc2) * inv
    f2 = -(L.k2 * y * y + mc2) * inv
    p = L.pg * C * iy
    v = dy * dy * iC * iC * iC
    return (L.m11, f1, L.m21, f2), (L.c1 * v + p, L.c2 * v - p)


def inverse_dynamics_rows(L: Linkage, y, dy, geometry, ddP):
    """Gamma = M ddP + N."""
    (m11, m12, m21, m22), (n1, n2) = mass_and_forces(L, y, dy, geometry)
    return m11 * ddP[0] + m12 * ddP[1] + n1, m21 * ddP[0] + m22 * ddP[1] + n2


def forward_dynamics_rows(L: Linkage, y, dy, geometry, Gamma):
    """ddP = M^-1 (Gamma - N), in closed form.

    With ``Q = m11 (k2 y^2 + m C^2 + J_t) + m21 (k1 y^2 + m C^2 + J_t)`` the determinant
    is ``det M = -Q / (2 C y)``, so ``1 / det M = -2 C y / Q``: one division, and no
    cancellation between the two products of the 2x2 determinant.
    """
    C, iC, iy = geometry
    (m11, m12, m21, m22), (n1, n2) = mass_and_forces(L, y, dy, geometry)
    mc2 = L.m * C * C + L.jt
    Q = L.m11 * (L.k2 * y * y + mc2) + L.m21 * (L.k1 * y * y + mc2)
    idet = -2.0 * C * jnp.maximum(y, _TINY) / Q
    r0, r1 = Gamma[0] - n1, Gamma[1] - n2
    return (m22 * r0 - m12 * r1) * idet, (m11 * r1 - m21 * r0) * idet


# ------------------------------------------------------------------ user layout (..., 2)
def _at(params, P, dm, linkage_only):
    L = linkage(params, dm, without_actuators=linkage_only)
    y = jnp.asarray(P, dtype=float)[..., 1]
    return L, y, strut(L.a2, y)


def mass_matrix(params, P, dm=0.0, *, linkage=False):
    """M(P) of eq. 10 (2x2, not symmetric). ``linkage`` uses m_i - m_a (elastic plant)."""
    L, y, geo = _at(params, P, dm, linkage)
    (m11, m12, m21, m22), _ = mass_and_forces(L, y, jnp.zeros_like(y), geo)
    m11, m12, m21, m22 = jnp.broadcast_arrays(m11, m12, m21, m22)
    return jnp.stack([jnp.stack([m11, m12], -1), jnp.stack([m21, m22], -1)], -2)


def nonlinear_forces(params, P, dP, dm=0.0, *, linkage=False):
    """N(P, dP) of eq. 10: velocity and gravity forces at the actuators."""
    L, y, geo = _at(params, P, dm, linkage)
    _, N = mass_and_forces(L, y, jnp.asarray(dP, dtype=float)[..., 1], geo)
    return unpair(*N)


def inverse_dynamics(params, P, dP, ddP, dm=0.0, *, linkage=False):
    """The two actuator forces Gamma = M(P) ddP + N(P, dP) (eq. 10, corrected), in N.

    ``dm`` is the payload added to the platform mass. Vmappable and differentiable.
    """
    L, y, geo = _at(params, P, dm, linkage)
    dy = jnp.asarray(dP, dtype=float)[..., 1]
    return unpair(*inverse_dynamics_rows(L, y, dy, geo, pair(jnp.asarray(ddP, dtype=float))))


def forward_dynamics(params, P, dP, Gamma, dm=0.0, *, linkage=False):
    """ddP = M(P)^-1 (Gamma - N(P, dP)), solved in closed form."""
    L, y, geo = _at(params, P, dm, linkage)
    dy = jnp.asarray(dP, dtype=float)[..., 1]
    return unpair(*forward_dynamics_rows(L, y, dy, geo, pair(jnp.asarray(Gamma, dtype=float))))


def operational_inertia(params, P, dm=0.0, *, linkage=False):
    """The symmetric operational-space inertia J^T M (kg)."""
    J = jacobian(params, jnp.asarray(P, dtype=float))
    return jnp.swapaxes(J, -1, -2) @ mass_matrix(params, P, dm, linkage=linkage)


def joint_inertia(params, P, dm=0.0, *, linkage=False):
    """The symmetric joint-space inertia M J^-1 (kg): dq-space form of the same model."""
    return mass_matrix(params, P, dm, linkage=linkage) @ jacobian_inv(params, jnp.asarray(P, dtype=float))
