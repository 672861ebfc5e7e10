r"""``composite``: singular-perturbation composite control on computed torque (Spong 1987).

The slow part is the paper's ``ctc`` on the link measurement, unchanged:
:math:`\lambda = \ddot P_d + k_d \dot e + k_p e + k_i \int e`, :math:`e = P_d - \hat P`,
:math:`\Gamma_s = M(\hat P)\lambda + N(\hat P, \dot{\hat P})` (the full nominal model, no
payload). The fast part acts on the joint, from the motor encoders read beside the link
(measurement ``both``):

.. math::

    \Gamma = \Gamma_s + k_f\,(q + \delta_r - q_a) + k_v\,(\dot q + \dot\delta_r - \dot q_a),
    \qquad k_t\delta_r + b_t\dot\delta_r = \Gamma_{t,d} = \Gamma_s - m_a \ddot q_{cmd}

(:mod:`._joint`: :math:`\Gamma_{t,d} = M_L\lambda + N_L` is the force the springs must
transmit, and the motor reference :math:`q + \delta_r` holds the static and dynamic
deflection that transmits it through spring and damper; ``delta_r`` is two controller
states, after the two integrators of ``ctc``). Both fast terms
vanish on the slow manifold, where the actuator sits at :math:`q_{a,ref}` and moves with
the joint: there the loop is the rigid one, and its slow poles are ``ctc``'s, the roots
of :math:`s^3 + k_d s^2 + k_p s + k_i` (triple at :math:`-\omega` by default, as
:class:`._ctc.CTC`). :math:`k_v` damps the joint (the fast variable :math:`\dot q_a -
\dot q`), :math:`k_f` stiffens it. Measured at the actuator, both are collocated.

Fast-loop rule (:func:`._joint.fast_rule`): the actuator's pair with the link held,
:math:`m_a s^2 + (k_v + b_t)s + (k_f + k_t)`, at :math:`\omega_f = 3\omega_r` (87 rad/s), damping
ratio 0.7: :math:`k_f = m_a\omega_f^2 - k_t`, :math:`k_v = 2\zeta_f\omega_f m_a - b_t`
(nominal ``m_a``, ``k_t``, ``b_t``; never negative). The gains ``kf``, ``kv`` and the
filter use the nominal joint only: no payload, the calibrated ``k_t`` and ``b_t``.

Without the motor encoders (``link``, ``motor``, the rigid plant, whose joints are
rigid) the fast part is left out and the law is ``ctc``'s exactly: it degrades to the
paper's law rather than refusing to run.

Tuning (:class:`CompositeParameterisation`): the slow cubic as ``ctc``'s (a real pole
and a pair in the half disk of radius ``omega_r / 2``); the fast gains stay at the rule.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._rows import each
from ._base import AbstractController, Gains, computed_force
from ._constraint import AbstractParameterisation, cubic, cubic_inv
from ._joint import deflection_rate, fast_rule, joint_acceleration, motor_pair_poles


class CompositeGains(Gains):
    KEYS = ("kp", "kd", "ki", "kf", "kv")
    kp: jnp.ndarray
    kd: jnp.ndarray
    ki: jnp.ndarray
    kf: jnp.ndarray  # N/m: joint stiffening, on q_a,ref - q_a
    kv: jnp.ndarray  # N s/m: joint damping, on dq - dq_a


def composite_fast_gains(model, ratio=None, damping=None):
    """``(k_f, k_v)`` of the fast-loop rule (floats, N/m and N s/m)."""
    kw = {k: v for k, v in (("ratio", ratio), ("damping", damping)) if v is not None}
    wf, zf = fast_rule(model, **kw)
    m_a, k_t, b_t = float(model.m_a), float(model.k_t), float(model.b_t)
    return max(m_a * wf * wf - k_t, 0.0), max(2.0 * zf * wf * m_a - b_t, 0.0)


class CompositeParameterisation(AbstractParameterisation):
    """``composite``: the slow cubic from a real pole ``p`` and a pair (``w``, ``a``), as
    ``ctc``; ``kf``, ``kv`` at the fast-loop rule."""

    base_columns = ("p", "w", "a")

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "_fast", composite_fast_gains(self.controller.model))  # floats

    def _gains(self, u, R, eps):
        c2, c1, c0 = cubic(u, R)
        kf, kv = self._fast
        one = jnp.ones_like(c2)
        return CompositeGains(kp=c1, kd=c2, ki=c0, kf=kf * one, kv=kv * one)

    def _raw_row(self, d, i, R):
        return list(cubic_inv(d["kd"][i], d["kp"][i], d["ki"][i], R))


class Composite(AbstractController):
    """``composite``: ``ctc`` as the slow part plus joint damping and a deflection-holding
    motor reference from the motor encoders (``both``); ``ctc`` itself without them."""

    name = "composite"
    gains_type = CompositeGains
    parameterisation = CompositeParameterisation
    n_state = 4  # int e (2), the deflection reference delta_r (2)

    def law(self, k, meas, ref, state):
        g, L = k["g"], k["L"]
        integral, dr = state[:2], state[2:]
        e = each(lambda r, m: r - m, ref.P, meas.P)
        de = each(lambda r, m: r - m, ref.dP, meas.dP)
        lam = each(lambda dd, kd, de_, kp, e_, ki, c: dd + kd * de_ + kp * e_ + ki * c,
                   ref.ddP, g["kd"], de, g["kp"], e, g["ki"], integral)
        slow = computed_force(L, meas, lam)
        p = self.model
        ddq = joint_acceleration(L, meas, lam)
        ddr = deflection_rate(p, each(lambda Gs, a: Gs - p.m_a * a, slow, ddq), dr)
        if not meas.has_motor:
            return slow, tuple(e) + ddr
        force = each(lambda Gs, q, d, qa, dq, dd, dqa, kf, kv:
                     Gs + kf * (q + d - qa) + kv * (dq + dd - dqa),
                     slow, meas.q, dr, meas.qa, meas.dq, ddr, meas.dqa, g["kf"], g["kv"])
        return force, tuple(e) + ddr

    def default_gains(self, omega, P0):
        one = jnp.ones(2)
        kf, kv = composite_fast_gains(self.model)
        return CompositeGains(kp=3.0 * omega**2 * one, kd=3.0 * omega * one, ki=omega**3 * one,
                              kf=kf * one, kv=kv * one)

    def poles(self, gains, P0):
        """The slow (design) poles: ``ctc``'s cubic per axis."""
        return np.stack([np.roots([1.0, float(gains.kd[i]), float(gains.kp[i]), float(gains.ki[i])])
                         for i in range(2)])

    def fast_poles(self, gains):
        """The fast design pair per axis: m_a s^2 + (k_v + b_t) s + (k_f + k_t), link held."""
        p = self.model
        return np.stack([motor_pair_poles(p.m_a, float(gains.kf[i]) + float(p.k_t),
                                          float(gains.kv[i]) + float(p.b_t)) for i in range(2)])
