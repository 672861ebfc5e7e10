r"""``cascade``: link-space sliding mode with a payload estimate -> joint force -> motor loop.

**Slow (link) loop**: the paper's ``smc-bs`` on the link measurement, :math:`e = \hat P -
P_d`, :math:`S = \dot e + K e`, :math:`\psi = \ddot P_d - K\dot e - e - \gamma\,
\mathrm{sgn}(S) - \beta S`, with integral action shaped like the payload: a state
:math:`\hat d = (\hat d_x, \hat d_y)` (N, operational space) enters as the force

.. math::

    \hat F = (\hat d_x + \hat m\,\psi_x,\; \hat d_y + \hat m\,\psi_y), \qquad
    \hat m = \hat d_y / g,

that is, :math:`\hat d_y` is the weight of an estimated payload :math:`\hat m` that the
law also accelerates, so the compensation follows the pose (the load the nominal model
lacks, :math:`J^{-T}(0, \Delta m\,g)`, grows as :math:`C/y` near the low singularity) and
the motion. It adapts as :math:`\dot{\hat d} = -\Lambda(\hat P)\,\mathrm{diag}(k_a)\,S`
(:math:`\Lambda = J^T M` the nominal operational inertia of what the estimate's force
accelerates: the linkage alone, :math:`J^T M_L`, when the joint loop runs, since the
motor loop then delivers the joint force to the linkage; the whole robot without the
motor encoders): in acceleration units
:math:`w = \Lambda^{-1}\hat F` each axis then has :math:`\dot w = -k_a S`, so the nominal
linear error dynamics decouple per axis,
:math:`\dot e = S - Ke`, :math:`\dot S = -e - \beta_e S + \tilde w`,
:math:`\dot{\tilde w} = -k_a S`, with the characteristic polynomial

.. math::

    s^3 + (K + \beta_e)s^2 + (K\beta_e + k_a + 1)s + k_a K,
    \qquad \beta_e = \beta + \gamma/\varepsilon

(``tanh``/``sat``: the boundary layer's slope counts; the design keeps it inside the
bound). Pole placement: a triple pole at :math:`-\omega`: :math:`(K - \omega)^3 = K`
(the real root above :math:`\omega`), :math:`\beta_e = 3\omega - K`,
:math:`k_a = \omega^3 / K`; half of :math:`\beta_e` goes to the switching term
(:data:`SWITCH_SHARE`), with :math:`\varepsilon` = ``DEFAULT_EPS``. At omega = 10:
K = 12.31, beta_e = 17.69, k_a = 81.2 1/s^2. The equilibrium start finds :math:`\hat m`
equal to the true payload, so the robot is not dropped; the switching gain need not
cover the payload.

The slow law's force :math:`\Gamma_s = M\psi + N + J^{-T}\hat F` (full nominal model)
splits into the joint force :math:`\Gamma_{t,d} = \Gamma_s - m_a\ddot q_{cmd}` and the
actuator's share (:mod:`._joint`).

**Fast (motor) loop**, from the motor encoders read beside the link (``both``): the
measured spring force fed forward and a collocated PD on the actuator around the motor
reference :math:`q_{a,ref} = q + \delta_r`, the deflection that transmits
:math:`\Gamma_{t,d}` through spring and damper (:mod:`._joint`:
:math:`k_t\delta_r + b_t\dot\delta_r = \Gamma_{t,d}`, at rest the static deflection
:math:`\Gamma_{t,d}/k_t`):

.. math::

    \Gamma = \hat\Gamma_t + b\,\dot q_a + m_a\big[\ddot q_{cmd}
    + \omega_f^2 (q + \delta_r - q_a) + 2\zeta_f\omega_f(\dot q + \dot\delta_r - \dot q_a)\big],
    \qquad \hat\Gamma_t = k_t(q_a - q) + b_t(\dot q_a - \dot q).

With the spring force cancelled the actuator is a free mass under the PD, so its pair
(link held) sits at the rule's :math:`\omega_f = 3\omega_r` (87 rad/s), :math:`\zeta_f = 0.7`
(``wf``, ``zf``; nominal ``m_a``, ``b``, ``k_t``, ``b_t`` only).

Without the motor encoders (``link``, ``motor``, the rigid plant) the law is its slow
part, :math:`\Gamma_s`: the adaptive ``smc-bs`` on the rigid model.

Tuning (:class:`CascadeParameterisation`): the slow cubic from a real pole and a pair in
the half disk (as ``ctc``), solved for ``(K, beta_e, k_a)``; a raw column for the share of
``beta_e`` in the switching term; ``eps``, ``wf``, ``zf`` fixed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import GainError
from .._rows import each
from ..model._kinematics import joint_force_rows, operational_force_rows, strut
from ..model._dynamics import linkage, mass_and_forces
from ._base import AbstractController, Gains, computed_force, switch
from ._constraint import (
    DELTA, AbstractParameterisation, bisect_segment, companion_roots, cubic, cubic_inv, sig_inv,
)
from ._joint import deflection_rate, fast_rule, joint_acceleration, motor_pair_poles, spring_force
from ._smc import DEFAULT_EPS

SWITCH_SHARE = 0.5  # of beta_e given to gamma/eps by the pole placement


class CascadeGains(Gains):
    KEYS = ("k", "beta", "gamma", "eps", "ka", "wf", "zf")
    k: jnp.ndarray
    beta: jnp.ndarray
    gamma: jnp.ndarray
    eps: jnp.ndarray
    ka: jnp.ndarray  # 1/s^2: payload-shaped integral action
    wf: jnp.ndarray  # rad/s: the motor loop's natural frequency (link held)
    zf: jnp.ndarray  # 1: its damping ratio


def _cubic_of(g, i):
    K, be, ka = float(g["k"][i]), float(g["beta"][i]) + float(g["gamma"][i]) / float(g["eps"][i]), float(g["ka"][i])
    return K + be, K * be + ka + 1.0, ka * K


def triple_pole_gains(omega: float):
    """``(K, beta_e, k_a)`` placing the slow cubic's triple pole at ``-omega``."""
    u = max(r.real for r in np.roots([1.0, 0.0, -1.0, -float(omega)]) if abs(r.imag) < 1e-9)
    K = float(omega) + u
    be = 3.0 * omega - K
    if not be > 0:
        raise GainError(f"omega = {omega} rad/s: the cascade's triple pole needs 3 omega > K "
                        f"(K = {K:.3g}); use omega >= 2")
    return K, be, omega**3 / K


def _solve_k(c2, c1, c0):
    """A root K in (0, c2) of K^3 - c2 K^2 + (c1 - 1) K - c0 (which exists when
    c2 (c1 - 1) > c0): bisection without gradient, then one Newton step for it."""
    f = lambda K, c2, c1, c0: ((K - c2) * K + (c1 - 1.0)) * K - c0
    s2, s1, s0 = (jax.lax.stop_gradient(c) for c in (c2, c1, c0))

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        neg = f(mid, s2, s1, s0) < 0
        return jnp.where(neg, mid, lo), jnp.where(neg, hi, mid)

    lo, hi = jax.lax.fori_loop(0, 60, body, (jnp.zeros_like(s2), s2))
    K0 = 0.5 * (lo + hi)
    df = (3.0 * K0 - 2.0 * s2) * K0 + (s1 - 1.0)
    return K0 - (f(K0, c2, c1, c0) - f(K0, s2, s1, s0)) / df


class CascadeParameterisation(AbstractParameterisation):
    """``cascade``: the slow cubic ``(s + p)(s^2 + a s + b)`` in the half disk (``ctc``'s
    raw columns), retracted towards a triple pole at ``R/2`` where it has no gains (the
    smc-bs structure needs ``c2 (c1 - 1) > c0``), and the share ``f`` of ``beta_e`` in
    the switching term (``gamma = f beta_e eps``)."""

    base_columns = ("p", "w", "a", "f")

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "_fast", fast_rule(self.controller.model))  # floats, outside jit

    def _ok(self, c, R):
        c2, c1, c0 = c
        roots = companion_roots((jnp.ones_like(c2), c2, c1, c0))
        inside = jnp.all(roots.real < 0, axis=-1) & jnp.all(jnp.abs(roots) <= R, axis=-1)
        return inside & (c2 * (c1 - 1.0) > c0 * (1.0 + 1e-6))

    def _gains(self, u, R, eps):
        raw = jnp.stack(cubic(u[:, :3], R))
        w = 0.5 * R
        centre = jnp.stack([jnp.full(2, 3 * w), jnp.full(2, 3 * w * w), jnp.full(2, w ** 3)])
        t = bisect_segment(lambda t: self._ok(centre + t * (jax.lax.stop_gradient(raw) - centre), R * 1.0))
        c2, c1, c0 = centre + t * (raw - centre)
        K = _solve_k(c2, c1, c0)
        be = c2 - K
        ka = c0 / K
        f = (1.0 - DELTA) * jax.nn.sigmoid(u[:, 3])
        e = jnp.full(2, DEFAULT_EPS if eps is None else eps, dtype=float)
        wf, zf = self._fast
        one = jnp.ones(2)
        return CascadeGains(k=K, beta=(1.0 - f) * be, gamma=f * be * e, eps=e, ka=ka,
                            wf=wf * one, zf=zf * one)

    def _raw_row(self, d, i, R):
        c2, c1, c0 = _cubic_of(d, i)
        be = c2 - d["k"][i]
        f = (d["gamma"][i] / d["eps"][i]) / be if be > 0 else SWITCH_SHARE
        return list(cubic_inv(c2, c1, c0, R)) + [float(sig_inv(f / (1.0 - DELTA)))]


def _inertia_columns(L, meas):
    """The nominal operational inertia Lambda = J^T M at P^, as (L_xx, L_xy, L_yx, L_yy)."""
    y = meas.P[1]
    geo = strut(L.a2, y)
    (m11, m12, m21, m22), _ = mass_and_forces(L, y, meas.dP[1], geo)
    lxx, lyx = operational_force_rows(y, geo[1], (m11, m21))
    lxy, lyy = operational_force_rows(y, geo[1], (m12, m22))
    return lxx, lxy, lyx, lyy


class Cascade(AbstractController):
    """``cascade``: adaptive ``smc-bs`` on the link -> desired joint force -> a motor loop
    with the measured spring force fed forward (``both``); the slow part alone without the
    motor encoders."""

    name = "cascade"
    gains_type = CascadeGains
    parameterisation = CascadeParameterisation
    n_state = 4  # the operational-space force estimate (d_x, d_y) in N, delta_r (2) in m

    def prepare(self, gains) -> dict:
        k = super().prepare(gains)
        k["L_link"] = linkage(self.model, without_actuators=True)
        return k

    def law(self, k, meas, ref, state):
        g, L, p = k["g"], k["L"], self.model
        e = each(lambda m, r: m - r, meas.P, ref.P)
        de = each(lambda m, r: m - r, meas.dP, ref.dP)
        S = each(lambda de_, k_, e_: de_ + k_ * e_, de, g["k"], e)
        psi = each(lambda dd, k_, de_, e_, gam, S_, ie, beta: dd - k_ * de_ - e_
                   - gam * switch(S_, ie, self.sign) - beta * S_,
                   ref.ddP, g["k"], de, e, g["gamma"], S, g["ieps"], g["beta"])
        ig = jnp.where(p.g > 0, 1.0 / jnp.where(p.g > 0, p.g, 1.0), 0.0)
        d_hat, dr = state[:2], state[2:]
        m_hat = d_hat[1] * ig
        F_hat = (d_hat[0] + m_hat * psi[0], d_hat[1] + m_hat * psi[1])
        y = meas.P[1]
        C, _, iy = strut(L.a2, y)
        slow = each(lambda a, b: a + b, computed_force(L, meas, psi), joint_force_rows(C, iy, F_hat))
        lxx, lxy, lyx, lyy = _inertia_columns(k["L_link"] if meas.has_motor else L, meas)
        wS = each(lambda ka, s: ka * s, g["ka"], S)
        dd = (-(lxx * wS[0] + lxy * wS[1]), -(lyx * wS[0] + lyy * wS[1]))
        ddq = joint_acceleration(L, meas, psi)
        ddr = deflection_rate(p, each(lambda Gs, a: Gs - p.m_a * a, slow, ddq), dr)
        if not meas.has_motor:
            return slow, dd + ddr
        gt = spring_force(p, meas)
        force = each(lambda a, q, d, qa, dq, dd_, dqa, gt_, wf, zf:
                     gt_ + p.b * dqa + p.m_a * (a + wf * wf * (q + d - qa)
                                                + 2.0 * zf * wf * (dq + dd_ - dqa)),
                     ddq, meas.q, dr, meas.qa, meas.dq, ddr, meas.dqa, gt, g["wf"], g["zf"])
        return force, dd + ddr

    def default_gains(self, omega, P0):
        K, be, ka = triple_pole_gains(omega)
        wf, zf = fast_rule(self.model)
        one = jnp.ones(2)
        return CascadeGains(k=K * one, beta=(1.0 - SWITCH_SHARE) * be * one,
                            gamma=SWITCH_SHARE * be * DEFAULT_EPS * one, eps=DEFAULT_EPS * one,
                            ka=ka * one, wf=wf * one, zf=zf * one)

    def poles(self, gains, P0):
        """The slow (design) poles per axis, the boundary layer's slope counted."""
        d = gains.as_dict()
        return np.stack([np.roots([1.0, *_cubic_of(d, i)]) for i in range(2)])

    def fast_poles(self, gains):
        """The motor loop's design pair per axis (link held): s^2 + 2 zf wf s + wf^2."""
        return np.stack([motor_pair_poles(1.0, float(gains.wf[i]) ** 2,
                                          2.0 * float(gains.zf[i]) * float(gains.wf[i]))
                         for i in range(2)])
