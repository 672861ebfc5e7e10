r"""What the elastic-aware laws share: the joint (fast) loop and its design rule.

The elastic plant's actuator ``i`` is a mass :math:`m_a` joined to the linkage by a
spring-damper, :math:`\Gamma_t = k_t (q_a - q) + b_t (\dot q_a - \dot q)`. On the rigid
model the actuator moves with the joint, and the rigid law's force
:math:`\Gamma_s = M(\hat P)\,a + N(\hat P, \dot{\hat P})` for a commanded acceleration
:math:`a` splits exactly into what the actuator mass takes and what the spring has to
transmit to the linkage (MODEL.md: :math:`m_i = m_{Li} + m_a`):

.. math::

    \Gamma_s = \underbrace{M_L a + N_L}_{\Gamma_{t,d}} + m_a \ddot q_{cmd},
    \qquad \ddot q_{cmd} = J a + \dot J \dot P
    = \big(a_x \pm (\tfrac{y}{C} a_y + \tfrac{a^2}{C^3}\dot y^2)\big).

The *motor reference* holding that joint force is the joint position plus the static (and
dynamic) deflection, :math:`q_{a,ref} = q + \delta_r`. Because the joint also has its
damper, the deflection that transmits :math:`\Gamma_{t,d}` is not :math:`\Gamma_{t,d} /
k_t` (holding the actuator there would transmit :math:`\Gamma_{t,d} + (b_t/k_t)\,
\dot\Gamma_{t,d}`, a lead of :math:`b_t/k_t` = 19.5 ms that moves the slow poles by tens
of per cent however fast the joint loop) but the output of the first-order filter

.. math::

    k_t\,\delta_r + b_t\,\dot\delta_r = \Gamma_{t,d}
    \quad (\text{at rest } \delta_r = \Gamma_{t,d}/k_t, \text{ the static deflection}),

two controller states (:func:`deflection_rate`; ``b_t`` floored at ``1e-3 k_t``), with the
velocity reference :math:`\dot q + \dot\delta_r`. With the actuator held on that reference
the springs transmit :math:`\Gamma_{t,d}` exactly, so the slow loop is the rigid design's
in the limit of a fast joint loop (the tests check the slow poles converge to it).

Fast-loop rule (:func:`fast_rule`), from the nominal joint parameters only (no payload;
the calibrated ``k_t``, ``b_t`` and the assumed ``m_a`` of the controller's model): with
the link held still, the actuator's own pair sits at :math:`\omega_f =`
:data:`FAST_RATIO` :math:`\cdot\,\omega_r` with damping ratio :data:`FAST_DAMPING`
(:math:`\omega_r` the calibrated lower elastic mode, 29 rad/s). Moving link added, the
joint mode of the closed loop is the pair of
:math:`s^2 + (2\zeta_f\omega_f + \Lambda_q^{-1} b_t)s + \omega_f^2 + \Lambda_q^{-1} k_t`
(:math:`\Lambda_q` the joint-space inertia of the linkage), at least :math:`\omega_f`:
a time-scale separation of about nine from the slow loop at ``omega = 10`` (at 2 omega_r the
summed IAE of ``cascade`` over T1-T4 x dm {0, 0.816} was 2.4 times larger, 1.52e-3 against
6.4e-4 m s, at the same ISV).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..model._kinematics import strut

FAST_RATIO = 3.0  # omega_f = FAST_RATIO * omega_r
FAST_DAMPING = 0.7  # zeta_f


def fast_rule(model, ratio: float = FAST_RATIO, damping: float = FAST_DAMPING):
    """``(omega_f, zeta_f)`` of the joint loop's rule, from the nominal model (floats)."""
    return ratio * float(model.omega_r), float(damping)


def joint_acceleration(L, meas, acc):
    """ddq = J(P^) acc + (dJ/dt) dP^ of the commanded operational acceleration ``acc``
    (rows): ``acc_x +- (y/C acc_y + a^2 dy^2 / C^3)``."""
    y, dy = meas.P[1], meas.dP[1]
    C, iC, _ = strut(L.a2, y)
    v = y * iC * acc[1] + L.a2 * iC * iC * iC * dy * dy
    return acc[0] + v, acc[0] - v


def deflection_rate(model, force, deflection):
    """d delta_r / dt = (Gamma_t,d - k_t delta_r) / b_t (rows), b_t floored at 1e-3 k_t."""
    bt = jnp.maximum(model.b_t, 1e-3 * model.k_t)
    return tuple((f - model.k_t * d) / bt for f, d in zip(force, deflection))


def spring_force(model, meas):
    """The joint force the springs transmit, measured: k_t (q_a - q) + b_t (dq_a - dq)."""
    return tuple(model.k_t * (qa - q) + model.b_t * (dqa - dq)
                 for qa, q, dqa, dq in zip(meas.qa, meas.q, meas.dqa, meas.dq))


def motor_pair_poles(m_a, stiffness, damping):
    """Roots of m_a s^2 + damping s + stiffness (the actuator's pair, link held)."""
    return np.roots([float(m_a), float(damping), float(stiffness)])
