r"""PID control in joint space (eqs. 30-31) and in operational space (eqs. 32-33).

Joint space: :math:`\Gamma = g_p \varepsilon_q + g_d \dot\varepsilon_q + g_i \int
\varepsilon_q`, :math:`\varepsilon_q = \mathrm{IGM}(P_d) - \hat q`. Operational space:
:math:`\Gamma = J^{-T}(\hat P)\,[g_p \varepsilon_p + g_d \dot\varepsilon_p + g_i \int
\varepsilon_p]`, :math:`\varepsilon_p = P_d - \hat P`.

Pole placement (a real triple pole at :math:`-\omega` for an axis of effective mass
:math:`m_{eq}`, the diagonal of the joint- resp. operational-space inertia of the
nominal model at the start pose): :math:`g_d = 3\omega m_{eq}`,
:math:`g_p = 3\omega^2 m_{eq}`, :math:`g_i = \omega^3 m_{eq}`; the nominal poles are the
roots of :math:`m_{eq} s^3 + g_d s^2 + g_p s + g_i`.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._rows import each
from ..model._dynamics import joint_inertia, operational_inertia
from ..model._kinematics import igm_rows, joint_force_rows, joint_velocity_rows, strut
from ._base import AbstractController, Gains


class PIDGains(Gains):
    KEYS = ("gp", "gd", "gi")
    gp: jnp.ndarray
    gd: jnp.ndarray
    gi: jnp.ndarray


def _triple_pole(omega, m_eq):
    m_eq = jnp.asarray(m_eq)
    return PIDGains(gp=3.0 * omega**2 * m_eq, gd=3.0 * omega * m_eq, gi=omega**3 * m_eq)


def _pid(g, e, de, integral):
    return each(lambda gp, e_, gd, de_, gi, c: gp * e_ + gd * de_ + gi * c,
                g["gp"], e, g["gd"], de, g["gi"], integral)


def _pid_poles(gains, m_eq):
    return np.stack([np.roots([float(m_eq[i]), float(gains.gd[i]), float(gains.gp[i]),
                               float(gains.gi[i])]) for i in range(2)])


class PIDJoint(AbstractController):
    """``pid-joint``: independent PID on each cart position."""

    name = "pid-joint"
    gains_type = PIDGains
    n_state = 2

    def effective_mass(self, P0):
        return jnp.diagonal(joint_inertia(self.model, jnp.asarray(P0, dtype=float)))

    def law(self, k, meas, ref, state):
        Cd, iCd, _ = strut(k["L"].a2, ref.P[1])
        eq = each(lambda d, m: d - m, igm_rows(Cd, ref.P[0]), meas.q)
        deq = each(lambda d, m: d - m, joint_velocity_rows(ref.P[1], iCd, *ref.dP), meas.dq)
        return _pid(k["g"], eq, deq, state), eq

    def default_gains(self, omega, P0):
        return _triple_pole(omega, self.effective_mass(P0))

    def poles(self, gains, P0):
        return _pid_poles(gains, np.asarray(self.effective_mass(P0)))


class PIDOp(AbstractController):
    """``pid-op``: PID on the operational error, mapped to the actuators by J^-T."""

    name = "pid-op"
    gains_type = PIDGains
    n_state = 2

    def effective_mass(self, P0):
        return jnp.diagonal(operational_inertia(self.model, jnp.asarray(P0, dtype=float)))

    def law(self, k, meas, ref, state):
        ep = each(lambda r, m: r - m, ref.P, meas.P)
        dep = each(lambda r, m: r - m, ref.dP, meas.dP)
        C, _, iy = strut(k["L"].a2, meas.P[1])
        return joint_force_rows(C, iy, _pid(k["g"], ep, dep, state)), ep

    def default_gains(self, omega, P0):
        return _triple_pole(omega, self.effective_mass(P0))

    def poles(self, gains, P0):
        return _pid_poles(gains, np.asarray(self.effective_mass(P0)))
