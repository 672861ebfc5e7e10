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
"""

from __future__ import annotations

import jax.numpy as jnp

from ._kinematics import _safe_y, strut_c


class _Masses:
    """The mass numbers of one use of the model (nominal, payload, or linkage)."""

    __slots__ = ("m", "m1", "m2")

    def __init__(self, m, m1, m2):
        self.m, self.m1, self.m2 = m, m1, m2


def _masses(params, dm=0.0, linkage=False):
    off = params.m_a if linkage else 0.0
    return _Masses(params.m + dm, params.m1 - off, params.m2 - off)


def _terms(params, mass: _Masses, P, dP):
    """(M as its four entries, N as its two entries) of the model with these masses."""
    y, dy = P[..., 1], dP[..., 1]
    lam1, lam2 = params.ms1 / params.a, params.ms2 / params.a
    jt = params.J1 + params.J2
    c = strut_c(params, y)
    ys = _safe_y(y)
    k1 = 2.0 * mass.m1 - 3.0 * lam1 - lam2
    k2 = 2.0 * mass.m2 - 3.0 * lam2 - lam1
    m11 = mass.m1 + 0.5 * (mass.m - lam1 + lam2)
    m21 = mass.m2 + 0.5 * (mass.m - lam2 + lam1)
    mc2 = mass.m * c * c + jt
    f1 = (k1 * y * y + mc2) / (2.0 * c * ys)
    f2 = -(k2 * y * y + mc2) / (2.0 * c * ys)
    c3 = 2.0 * c * c * c
    dy2 = dy * dy
    p = (mass.m + lam1 + lam2) * params.g * c / (2.0 * ys)
    n1 = (k1 * params.a**2 + jt) * dy2 / c3 + p
    n2 = -(k2 * params.a**2 + jt) * dy2 / c3 - p
    return (m11, f1, m21, f2), (n1, n2)


def _stack2x2(m11, m12, m21, m22):
    return jnp.stack([jnp.stack([m11, m12], -1), jnp.stack([m21, m22], -1)], -2)


def _solve2(mats, rhs0, rhs1):
    """Closed-form solve of the 2x2 system [[m11, m12], [m21, m22]] z = rhs (no linalg.solve)."""
    m11, m12, m21, m22 = mats
    det = m11 * m22 - m12 * m21
    return jnp.stack([(m22 * rhs0 - m12 * rhs1) / det, (m11 * rhs1 - m21 * rhs0) / det], -1)


def mass_matrix(params, P, dm=0.0, *, linkage=False):
    """M(P) of eq. 10 (2x2, not symmetric). ``linkage`` uses m_i - m_a (elastic plant)."""
    P = jnp.asarray(P, dtype=float)
    mats, _ = _terms(params, _masses(params, dm, linkage), P, jnp.zeros_like(P))
    return _stack2x2(*mats)


def nonlinear_forces(params, P, dP, dm=0.0, *, linkage=False):
    """N(P, dP) of eq. 10: velocity and gravity forces at the actuators."""
    P, dP = jnp.asarray(P, dtype=float), jnp.asarray(dP, dtype=float)
    _, (n1, n2) = _terms(params, _masses(params, dm, linkage), P, dP)
    return jnp.stack([n1, n2], -1)


def inverse_dynamics(params, P, dP, ddP, dm=0.0, *, linkage=False):
    """The two actuator forces Gamma = M(P) ddP + N(P, dP) (eq. 10, corrected), in N.

    ``dm`` is the payload added to the platform mass. Vmappable and differentiable.
    """
    P, dP, ddP = (jnp.asarray(v, dtype=float) for v in (P, dP, ddP))
    (m11, m12, m21, m22), (n1, n2) = _terms(params, _masses(params, dm, linkage), P, dP)
    return jnp.stack([m11 * ddP[..., 0] + m12 * ddP[..., 1] + n1,
                      m21 * ddP[..., 0] + m22 * ddP[..., 1] + n2], -1)


def forward_dynamics(params, P, dP, Gamma, dm=0.0, *, linkage=False):
    """ddP = M(P)^-1 (Gamma - N(P, dP)), solved in closed form."""
    P, dP, Gamma = (jnp.asarray(v, dtype=float) for v in (P, dP, Gamma))
    mats, (n1, n2) = _terms(params, _masses(params, dm, linkage), P, dP)
    return _solve2(mats, Gamma[..., 0] - n1, Gamma[..., 1] - n2)


def operational_inertia(params, P, dm=0.0, *, linkage=False):
    """The symmetric operational-space inertia J^T M (kg)."""
    from ._kinematics import jacobian

    J = jacobian(params, jnp.asarray(P, dtype=float))
    return jnp.swapaxes(J, -1, -2) @ mass_matrix(params, P, dm, linkage=linkage)


def joint_inertia(params, P, dm=0.0, *, linkage=False):
    """The symmetric joint-space inertia M J^-1 (kg): dq-space form of the same model."""
    from ._kinematics import jacobian_inv

    return mass_matrix(params, P, dm, linkage=linkage) @ jacobian_inv(params, jnp.asarray(P, dtype=float))
