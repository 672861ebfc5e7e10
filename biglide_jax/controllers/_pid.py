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

Tuning parameterisation (:class:`PIDParameterisation`, both families): the cubic of
:func:`._constraint.cubic` scaled by the effective mass, but the nominal poles depend on
the start pose (``m_eq`` varies over the workspace). The cubic is built at the lightest
effective mass of the scenario set (there the poles are fastest: a lighter mass moves
the real pole out along the root locus; from y = 0.06 to 0.025 m the joint-space mass
grows by 27 %, and a triple pole at 7.25 rad/s for the heavier mass becomes a pole at
18 rad/s for the lighter); if at another start pose a pole leaves the region the gains
are pulled towards a centre point feasible at every pose (a bisection on the segment,
24 halvings, keeping only points that were checked feasible at every pose). The result
is feasible at every start pose of the set.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._rows import each
from ..model._dynamics import joint_inertia, operational_inertia
from ..model._kinematics import igm_rows, joint_force_rows, joint_velocity_rows, strut
from .._errors import ConfigError
from ._base import AbstractController, Gains
from ._constraint import AbstractParameterisation, bisect_segment, companion_roots, cubic, cubic_inv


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


def _pid_feasible(g, ms, R):
    """Per axis: the cubic m s^3 + gd s^2 + gp s + gi feasible at every mass row of ms."""
    gp, gd, gi = g[0], g[1], g[2]
    ok = jnp.ones(2, dtype=bool)
    for j in range(ms.shape[0]):
        roots = companion_roots((ms[j], gd, gp, gi))
        ok = ok & jnp.all(roots.real < 0, axis=-1) & jnp.all(jnp.abs(roots) <= R, axis=-1)
        # Hurwitz check in closed form too (eigvals round-off near the imaginary axis)
        ok = ok & (gd > 0) & (gp > 0) & (gi > 0) & (gd * gp > ms[j] * gi)
    return ok


def _pid_feasible_np(g, ms, R):
    return np.asarray(_pid_feasible(jnp.asarray(g), jnp.asarray(ms), R))


class PIDParameterisation(AbstractParameterisation):
    """``pid-joint`` / ``pid-op``: the cubic at each axis' lightest effective mass over the
    start poses, retracted towards a centre point feasible at every pose."""

    base_columns = ("p", "w", "a")
    pose_dependent = True

    def __post_init__(self):
        super().__post_init__()
        if not self.poses:
            raise ConfigError("the PID parameterisation needs the scenario start poses")
        # computed once, outside any trace (inside jit every jnp op is staged)
        with jax.ensure_compile_time_eval():
            ms = np.stack([np.asarray(self.controller.effective_mass(jnp.asarray(P, dtype=float)))
                           for P in self.poses])
            ms = np.sort(ms, axis=0)  # per axis, lightest first
            object.__setattr__(self, "_ms", ms)
            object.__setattr__(self, "_centre_g", self._make_centre())

    def _masses(self):
        """Per-axis effective masses over the start poses, shape (n_poses, 2), each column
        sorted lightest first (the rows are not poses)."""
        return self._ms

    def start_gains(self, omega: float):
        """Pole placement at ``omega``: a triple pole for each axis' lightest mass (not
        feasible at every start pose when the masses vary much)."""
        return _triple_pole(omega, self._ms[0])

    def initial_gains(self, omega: float):
        """:meth:`start_gains`, retracted until feasible at every start pose."""
        return self.gains(jnp.asarray(self.raw_from_gains(self.start_gains(omega))))

    def _gains(self, u, R, eps):
        c2, c1, c0 = cubic(u, R)
        ms = jnp.asarray(self._masses())
        m0 = ms[0]
        raw = jnp.stack([c1 * m0, c2 * m0, c0 * m0])  # gp, gd, gi
        centre = jnp.asarray(self._centre_g)
        t = self._retract(jax.lax.stop_gradient(raw), centre, ms)
        g = centre + t * (raw - centre)
        return PIDGains(gp=g[0], gd=g[1], gi=g[2])

    def _make_centre(self):
        """PID gains feasible at every mass of the set, the retraction's anchor: a real
        triple pole at R/2 for the lightest mass if that is feasible, else slower."""
        ms = self._ms
        m = ms[0]
        # poles (s + w)^2 (s + r w): r = 1 is the triple pole; a slower integral pole (small r)
        # keeps the cubic Hurwitz for masses up to (2 + r)(1 + 2r)/r times the lightest
        for r in (1.0, 0.3, 0.1, 0.03):
            for frac in (0.5, 0.35, 0.25, 0.15, 0.1, 0.05):
                w = frac * self.radius
                c2, c1, c0 = (2 + r) * w, (1 + 2 * r) * w * w, r * w ** 3
                centre = np.stack([c1 * m, c2 * m, c0 * m])
                if np.all(_pid_feasible_np(centre, ms, self.radius)):
                    return centre
        raise ConfigError("no feasible PID centre point: the effective masses over the scenario "
                          "start poses vary too much for one gain set")

    def _retract(self, raw, centre, ms):
        """Per axis, the largest t in [0, 1] (of a bisection) with centre + t (raw - centre)
        feasible at every mass; 1 when raw itself is feasible."""
        R = self.radius
        return bisect_segment(lambda t: _pid_feasible(centre + t * (raw - centre), ms, R))

    def _raw_row(self, d, i, R):
        m0 = self._masses()[0][i]
        return list(cubic_inv(d["gd"][i] / m0, d["gp"][i] / m0, d["gi"][i] / m0, R))

    def poles(self, gains, strict=None):
        """Nominal poles at every start pose, one entry per pose."""
        return {f"start ({P[0]:g}, {P[1]:g})": np.asarray(self.controller.poles(gains, jnp.asarray(P)))
                for P in self.poses}

    def baseline_poles(self, omega: float):
        """The poles of the controller's pole placement at each start pose, with that pose's
        own effective masses."""
        out = {}
        for P in self.poses:
            g = self.controller.default_gains(omega, jnp.asarray(P))
            out[f"start ({P[0]:g}, {P[1]:g})"] = np.asarray(self.controller.poles(g, jnp.asarray(P)))
        return out


class PIDJoint(AbstractController):
    """``pid-joint``: independent PID on each cart position."""

    name = "pid-joint"
    gains_type = PIDGains
    parameterisation = PIDParameterisation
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
    parameterisation = PIDParameterisation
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
