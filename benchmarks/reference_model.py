r"""The closed loop in plain NumPy, written from ``shared/spec/MODEL.md`` alone.

Nothing of ``biglide_jax`` is imported here: parameters come in as dicts of MODEL.md's
names (``Params.as_dict()`` gives one), gains as dicts of per-axis 2-vectors. The tests
use this model as the library's independent reference (the field at random states, and
whole rollouts under SciPy); the benchmark uses it as the SciPy baseline a user would
write and as the DOP853 reference every method's criteria are checked against.

What it covers:

* the rigid plant (the nominal model with ``m + dm``, ideal measurement, no friction) and
  the elastic plant (actuator masses, spring-dampers, the linkage with ``m_i - m_a``),
  with Stribeck friction ``smooth`` (tanh), ``exact`` (Karnopp stick-slip) or ``none``
  and ``link``, ``motor`` or ``both`` measurement (``both``: the link side as ``link``
  plus the motor encoders ``qa``, ``dqa``);
* the five controllers ``pid-joint``, ``pid-op``, ``ctc``, ``smc``, ``smc-bs`` with the
  sign options ``exact``, ``tanh``, ``sat``, and the two elastic-aware laws of issue 13,
  ``composite`` (ctc plus a joint loop) and ``cascade`` (adaptive smc-bs, joint force,
  motor loop), written again from their equations (the library's module docstrings);
* the quintic reference (held at ``P1`` after ``move_time``) and a held pose;
* the criteria integrands ``|P_d - P|`` (the true pose) and ``Gamma^2``;
* the closed-loop field ``f(t, z)`` on the flat state
  ``z = [plant state, controller state, IAE_x, IAE_y, ISV_1, ISV_2]``, the closed-loop
  rest state (``scipy.optimize.fsolve``) and a ``solve_ivp`` rollout with the failure
  events, and the same with the controller sampled at a given rate and its force held
  between samples (zero-order hold);
* an encoder model around a plant: the measured positions quantised to a step.

Arrays are component-first: a 2-vector is an array of shape ``(2, ...)`` and the state
``z`` has shape ``(nz,)`` (one state, as ``solve_ivp`` calls the field) or ``(nz, n)``
(n states at once, with ``t`` of shape ``(n,)``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import fsolve

# The Karnopp stick band of the exact friction law (MODEL.md leaves its width to the
# implementation): inside |dq_a| < V_STICK the friction holds the cart, up to Gfs, and
# returns its residual velocity to zero with time constant TAU_STICK. The same numbers as
# the library's, copied rather than imported so that this model stays independent.
V_STICK = 1e-4  # m/s
TAU_STICK = 1e-3  # s

FRICTIONS = ("smooth", "exact", "none")
MEASUREMENTS = ("link", "motor", "both")
SIGNS = ("exact", "tanh", "sat")


# --------------------------------------------------------------------------------------
# Geometry and the rigid model
# --------------------------------------------------------------------------------------


def _vec(v0, v1):
    """The 2-vector (v0, v1), shape ``(2,) + shape of v0`` (np.stack is 5x slower here)."""
    return np.array((v0, v1))


def strut_c(a, y):
    """C(y) = sqrt(a^2 - y^2)."""
    return np.sqrt(a * a - y * y)


def igm(a, P):
    """q = (x - C, x + C)."""
    C = strut_c(a, P[1])
    return _vec(P[0] - C, P[0] + C)


def dgm(a, q):
    """P = ((q1 + q2)/2, sqrt(a^2 - ((q2 - q1)/2)^2))."""
    half = 0.5 * (q[1] - q[0])
    return _vec(0.5 * (q[0] + q[1]), np.sqrt(a * a - half * half))


def joint_velocity(a, P, dP):
    """dq = J dP, J = [[1, y/C], [1, -y/C]]."""
    r = P[1] / strut_c(a, P[1])
    return _vec(dP[0] + r * dP[1], dP[0] - r * dP[1])


def operational_velocity(a, P, dq):
    """dP = J^-1 dq: dx = (dq1 + dq2)/2, dy = (dq1 - dq2) C / (2y)."""
    s = strut_c(a, P[1]) / (2.0 * P[1])
    return _vec(0.5 * (dq[0] + dq[1]), s * (dq[0] - dq[1]))


def joint_force(a, P, F):
    """Gamma = J^-T F, J^-T = [[1/2, C/(2y)], [1/2, -C/(2y)]]."""
    s = strut_c(a, P[1]) / (2.0 * P[1])
    return _vec(0.5 * F[0] + s * F[1], 0.5 * F[0] - s * F[1])


def model_terms(pr, y, dy, m, m1, m2):
    """((m11, m12, m21, m22), N) of MODEL.md's rigid model with masses ``m, m1, m2``.

    ``pr`` gives the geometry and the struts (``a, ms1, ms2, J1, J2, g``); the masses
    are passed apart because the three uses differ (the controllers' nominal model, the
    rigid plant with the payload, the elastic plant's linkage with ``m_i - m_a``).
    """
    a = pr["a"]
    lam1, lam2 = pr["ms1"] / a, pr["ms2"] / a
    jt = pr["J1"] + pr["J2"]
    C = strut_c(a, y)
    k1 = 2.0 * m1 - 3.0 * lam1 - lam2
    k2 = 2.0 * m2 - 3.0 * lam2 - lam1
    m11 = m1 + 0.5 * (m - lam1 + lam2)
    m21 = m2 + 0.5 * (m - lam2 + lam1)
    f1 = (k1 * y * y + m * C * C + jt) / (2.0 * C * y)
    f2 = -(k2 * y * y + m * C * C + jt) / (2.0 * C * y)
    p = (m + lam1 + lam2) * pr["g"] * C / (2.0 * y)
    n1 = (k1 * a * a + jt) * dy * dy / (2.0 * C**3) + p
    n2 = -(k2 * a * a + jt) * dy * dy / (2.0 * C**3) - p
    return (m11, f1, m21, f2), _vec(n1, n2)


def apply_model(pr, masses, P, dP, acc):
    """Gamma = M(P) acc + N(P, dP)."""
    (m11, m12, m21, m22), N = model_terms(pr, P[1], dP[1], *masses)
    return _vec(m11 * acc[0] + m12 * acc[1], m21 * acc[0] + m22 * acc[1]) + N


def solve_model(pr, masses, P, dP, gamma):
    """ddP = M(P)^-1 (Gamma - N(P, dP)), by Cramer's rule."""
    (m11, m12, m21, m22), N = model_terms(pr, P[1], dP[1], *masses)
    r1, r2 = gamma[0] - N[0], gamma[1] - N[1]
    det = m11 * m22 - m12 * m21
    return _vec((m22 * r1 - m12 * r2) / det, (m11 * r2 - m21 * r1) / det)


def nominal_masses(pr):
    """(m, m1, m2) of the controllers' model: no payload, the full cart masses."""
    return pr["m"], pr["m1"], pr["m2"]


# --------------------------------------------------------------------------------------
# Friction and the plants
# --------------------------------------------------------------------------------------


def stribeck(pr, v):
    """Gfc + (Gfs - Gfc) exp(-(v / vs)^2)."""
    return pr["Gfc"] + (pr["Gfs"] - pr["Gfc"]) * np.exp(-((v / pr["vs"]) ** 2))


def friction_force(pr, law, v, applied):
    """Gamma_f of each actuator at velocity ``v``; ``applied`` is the net other force.

    ``smooth``: the Stribeck magnitude times ``tanh(v / v_eps)``. ``exact``: inside the
    stick band the friction takes the value (up to Gfs) that holds the cart, plus
    ``m_a v / TAU_STICK``, which brings a residual velocity back to zero (the Karnopp
    form of MODEL.md's stick branch); outside it, the magnitude times ``sign(v)``.
    """
    if law == "none":
        return np.zeros_like(v)
    if law == "smooth":
        return stribeck(pr, v) * np.tanh(v / pr["v_eps"])
    if law == "exact":
        stick = np.clip(applied + pr["m_a"] * v / TAU_STICK, -pr["Gfs"], pr["Gfs"])
        return np.where(np.abs(v) < V_STICK, stick, stribeck(pr, v) * np.sign(v))
    raise ValueError(f"unknown friction {law!r}; allowed: {', '.join(FRICTIONS)}")


@dataclasses.dataclass(frozen=True)
class Measurement:
    """What a controller sees: pose, pose velocity, joint positions, joint velocities, and
    with ``both`` the motor encoders (``qa``, ``dqa``; None otherwise)."""

    P: np.ndarray
    dP: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    qa: np.ndarray | None = None
    dqa: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class RigidPlant:
    """State ``[x, y, dx, dy]``: the rigid model with platform mass ``m + dm``."""

    params: dict
    dm: float = 0.0

    n_pos = 2

    @property
    def state_size(self):
        return 4

    def pose(self, x):
        return x[0:2]

    def actuators(self, x):
        return igm(self.params["a"], x[0:2])

    def measure(self, x):
        a, P, dP = self.params["a"], x[0:2], x[2:4]
        return Measurement(P, dP, igm(a, P), joint_velocity(a, P, dP))

    def field(self, x, gamma):
        pr = self.params
        ddP = solve_model(pr, (pr["m"] + self.dm, pr["m1"], pr["m2"]), x[0:2], x[2:4], gamma)
        return np.concatenate([x[2:4], ddP])

    def rest_state(self, P0):
        return np.concatenate([np.asarray(P0, float), np.zeros(2)])


@dataclasses.dataclass(frozen=True)
class ElasticPlant:
    """State ``[q_a1, q_a2, x, y, dq_a1, dq_a2, dx, dy]`` (MODEL.md, eqs. 39-42).

    ``Gamma = m_a ddq_a + b dq_a + Gamma_t + Gamma_f``,
    ``Gamma_t = k_t (q_a - IGM(P)) + b_t (dq_a - J dP) = M_L ddP + N_L``.
    """

    params: dict
    dm: float = 0.0
    friction: str = "smooth"
    measurement: str = "link"

    n_pos = 4

    def __post_init__(self):
        if self.friction not in FRICTIONS:
            raise ValueError(f"unknown friction {self.friction!r}")
        if self.measurement not in MEASUREMENTS:
            raise ValueError(f"unknown measurement {self.measurement!r}")

    @property
    def state_size(self):
        return 8

    @property
    def linkage_masses(self):
        pr = self.params
        return pr["m"] + self.dm, pr["m1"] - pr["m_a"], pr["m2"] - pr["m_a"]

    def pose(self, x):
        return x[2:4]

    def actuators(self, x):
        return x[0:2]

    def joint_force(self, x):
        pr = self.params
        qa, P, dqa, dP = x[0:2], x[2:4], x[4:6], x[6:8]
        return (pr["k_t"] * (qa - igm(pr["a"], P))
                + pr["b_t"] * (dqa - joint_velocity(pr["a"], P, dP)))

    def measure(self, x):
        a = self.params["a"]
        qa, P, dqa, dP = x[0:2], x[2:4], x[4:6], x[6:8]
        if self.measurement == "link":
            return Measurement(P, dP, igm(a, P), joint_velocity(a, P, dP))
        if self.measurement == "both":
            return Measurement(P, dP, igm(a, P), joint_velocity(a, P, dP), qa, dqa)
        P_hat = dgm(a, qa)
        return Measurement(P_hat, operational_velocity(a, P_hat, dqa), qa, dqa)

    def field(self, x, gamma):
        pr = self.params
        P, dqa, dP = x[2:4], x[4:6], x[6:8]
        gt = self.joint_force(x)
        applied = gamma - pr["b"] * dqa - gt
        ddqa = (applied - friction_force(pr, self.friction, dqa, applied)) / pr["m_a"]
        ddP = solve_model(pr, self.linkage_masses, P, dP, gt)
        return np.concatenate([dqa, dP, ddqa, ddP])

    def rest_state(self, P0):
        """The springs carrying the static load: q_a = IGM(P0) + N_L(P0, 0) / k_t."""
        pr = self.params
        P0 = np.asarray(P0, float)
        _, N = model_terms(pr, P0[1], 0.0, *self.linkage_masses)
        return np.concatenate([igm(pr["a"], P0) + N / pr["k_t"], P0, np.zeros(4)])


def quantise(v, quantum):
    """``v`` rounded to the nearest multiple of ``quantum`` (unchanged for ``quantum <= 0``)."""
    if quantum <= 0:
        return v
    return np.round(v / quantum) * quantum


@dataclasses.dataclass(frozen=True)
class QuantisedPlant:
    """``inner`` whose measured positions (pose and joints) are quantised to ``quantum`` m;
    velocities are measured exactly, and everything else is the inner plant's."""

    inner: object
    quantum: float

    def __getattr__(self, name):
        if name == "inner":  # not set yet (copy, pickle): no recursion
            raise AttributeError(name)
        return getattr(self.inner, name)

    def measure(self, x):
        m = self.inner.measure(x)
        qa = None if m.qa is None else quantise(m.qa, self.quantum)
        return Measurement(quantise(m.P, self.quantum), m.dP, quantise(m.q, self.quantum), m.dq,
                           qa, m.dqa)


# --------------------------------------------------------------------------------------
# References
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Quintic:
    """P0 + (P1 - P0) s(tau), s = 10 tau^3 - 15 tau^4 + 6 tau^5, tau = clip(t / move_time)."""

    P0: tuple
    P1: tuple
    move_time: float

    def __call__(self, t):
        """(P_d, dP_d, ddP_d) at ``t`` (a scalar or an array of times)."""
        tm = self.move_time
        tau = np.minimum(np.maximum(np.asarray(t, float) / tm, 0.0), 1.0)
        s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
        ds = 30.0 * tau**2 * (1.0 - tau) ** 2 / tm
        dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / tm**2
        (x0, y0), (x1, y1) = self.P0, self.P1
        dx, dy = x1 - x0, y1 - y0
        return _vec(x0 + dx * s, y0 + dy * s), _vec(dx * ds, dy * ds), _vec(dx * dds, dy * dds)

    @property
    def start(self):
        return np.asarray(self.P0, float)

    @property
    def breaks(self):
        """Times where the reference's jerk jumps (an integrator should stop there)."""
        return (self.move_time,)


@dataclasses.dataclass(frozen=True)
class Hold:
    """The reference frozen at ``P``."""

    P: tuple

    def __call__(self, t):
        shape = np.shape(t)
        zero = np.zeros(shape)
        return _vec(self.P[0] + zero, self.P[1] + zero), _vec(zero, zero), _vec(zero, zero)

    @property
    def start(self):
        return np.asarray(self.P, float)

    breaks = ()


# --------------------------------------------------------------------------------------
# Controllers
# --------------------------------------------------------------------------------------


def switching(S, eps, mode):
    """sgn(S) (``exact``), tanh(S / eps), or sat(S / eps) = clip(S / eps, -1, 1)."""
    if mode == "exact":
        return np.sign(S)
    if mode == "tanh":
        return np.tanh(S / eps)
    if mode == "sat":
        return np.clip(S / eps, -1.0, 1.0)
    raise ValueError(f"unknown sign mode {mode!r}; allowed: {', '.join(SIGNS)}")


def _pid_joint(md, sign, g, meas, ref, c):
    """Gamma = gp eps_q + gd deps_q + gi int eps_q, eps_q = IGM(P_d) - q_hat."""
    Pd, dPd, _ = ref
    eq = igm(md["a"], Pd) - meas.q
    deq = joint_velocity(md["a"], Pd, dPd) - meas.dq
    return g["gp"] * eq + g["gd"] * deq + g["gi"] * c, eq


def _pid_op(md, sign, g, meas, ref, c):
    """Gamma = J^-T(P_hat) [gp eps_p + gd deps_p + gi int eps_p], eps_p = P_d - P_hat."""
    Pd, dPd, _ = ref
    ep = Pd - meas.P
    dep = dPd - meas.dP
    F = g["gp"] * ep + g["gd"] * dep + g["gi"] * c
    return joint_force(md["a"], meas.P, F), ep


def _ctc(md, sign, g, meas, ref, c):
    """Gamma = M(P_hat) lam + N, lam = ddP_d + kd de + kp e + ki int e, e = P_d - P_hat."""
    Pd, dPd, ddPd = ref
    e = Pd - meas.P
    de = dPd - meas.dP
    lam = ddPd + g["kd"] * de + g["kp"] * e + g["ki"] * c
    return apply_model(md, nominal_masses(md), meas.P, meas.dP, lam), e


def _smc(md, sign, g, meas, ref, c):
    """S = de + lam e, Gamma = M (ddP_d - lam de - k S - eta sgn S) + N, e = P_hat - P_d."""
    Pd, dPd, ddPd = ref
    e = meas.P - Pd
    de = meas.dP - dPd
    S = de + g["lam"] * e
    v = ddPd - g["lam"] * de - g["k"] * S - g["eta"] * switching(S, g["eps"], sign)
    return apply_model(md, nominal_masses(md), meas.P, meas.dP, v), c


def _smc_bs(md, sign, g, meas, ref, c):
    """S = de + K e, Gamma = M psi + N, psi = ddP_d - K de - e - gamma sgn S - beta S."""
    Pd, dPd, ddPd = ref
    e = meas.P - Pd
    de = meas.dP - dPd
    S = de + g["k"] * e
    psi = ddPd - g["k"] * de - e - g["gamma"] * switching(S, g["eps"], sign) - g["beta"] * S
    return apply_model(md, nominal_masses(md), meas.P, meas.dP, psi), c


def _commanded_joint_acceleration(a, P, dP, acc):
    """d/dt (J dP) with dP' = acc: q_i'' = acc_x +- (r acc_y + r' dy), r = y / C,
    r' = dr/dy = a^2 / C^3."""
    C = strut_c(a, P[1])
    r, dr = P[1] / C, a * a / C**3
    v = r * acc[1] + dr * dP[1] * dP[1]
    return _vec(acc[0] + v, acc[0] - v)


def _linkage_masses(md, m):
    """(m, m1 - m_a, m2 - m_a): the linkage alone, as the springs drive it."""
    return m, md["m1"] - md["m_a"], md["m2"] - md["m_a"]


def _deflection_filter(md, Gt, d):
    """d' of the deflection reference: k_t d + b_t d' = Gt (b_t floored at 1e-3 k_t)."""
    return (Gt - md["k_t"] * d) / max(md["b_t"], 1e-3 * md["k_t"])


def _composite(md, sign, g, meas, ref, c):
    """ctc's Gamma_s plus, with motor encoders, kf (q + d - qa) + kv (dq + d' - dqa), where
    the deflection reference d follows k_t d + b_t d' = Gt_d = M_L lam + N_L (the linkage's
    share of the rigid law); c = (int e, d)."""
    Pd, dPd, ddPd = ref
    e = Pd - meas.P
    de = dPd - meas.dP
    lam = ddPd + g["kd"] * de + g["kp"] * e + g["ki"] * c[0:2]
    Gs = apply_model(md, nominal_masses(md), meas.P, meas.dP, lam)
    Gt = apply_model(md, _linkage_masses(md, md["m"]), meas.P, meas.dP, lam)
    dd = _deflection_filter(md, Gt, c[2:4])
    if meas.qa is None:
        return Gs, np.concatenate([e, dd])
    force = (Gs + g["kf"] * (meas.q + c[2:4] - meas.qa)
             + g["kv"] * (meas.dq + dd - meas.dqa))
    return force, np.concatenate([e, dd])


def _op_inertia(md, P, masses):
    """Lambda = J^T M of the model with ``masses`` (symmetric), as ((l11, l12), (l21, l22))."""
    (m11, m12, m21, m22), _ = model_terms(md, P[1], 0.0 * P[1], *masses)
    r = P[1] / strut_c(md["a"], P[1])
    return (m11 + m21, m12 + m22), (r * (m11 - m21), r * (m12 - m22))


def _cascade(md, sign, g, meas, ref, c):
    """Adaptive smc-bs -> joint force -> motor loop (the library's ``_cascade`` docstring).

    c = (d_x, d_y, r_1, r_2): the estimate (N), whose m_hat = d_y / g is added to the
    platform's mass in the model (with g = 0, d_y is a plain force), d' = -Lambda (ka S);
    and the deflection reference r, k_t r + b_t r' = Gt_d."""
    Pd, dPd, ddPd = ref
    e = meas.P - Pd
    de = meas.dP - dPd
    S = de + g["k"] * e
    psi = ddPd - g["k"] * de - e - g["gamma"] * switching(S, g["eps"], sign) - g["beta"] * S
    r = c[2:4]
    if md["g"] > 0:
        m_hat, extra = c[1] / md["g"], _vec(c[0], 0.0 * c[1])
    else:
        m_hat, extra = 0.0 * c[1], _vec(c[0], c[1])
    m0, m1, m2 = nominal_masses(md)
    Gs = apply_model(md, (m0 + m_hat, m1, m2), meas.P, meas.dP, psi) + joint_force(md["a"], meas.P, extra)
    # what the estimate's force accelerates: the linkage alone when the motor loop delivers
    # the joint force (motor encoders read), the whole robot otherwise
    masses = nominal_masses(md) if meas.qa is None else _linkage_masses(md, m0)
    (l11, l12), (l21, l22) = _op_inertia(md, meas.P, masses)
    w = g["ka"] * S
    Gt = (apply_model(md, _linkage_masses(md, m0 + m_hat), meas.P, meas.dP, psi)
          + joint_force(md["a"], meas.P, extra))
    dr = _deflection_filter(md, Gt, r)
    dc = np.concatenate([-_vec(l11 * w[0] + l12 * w[1], l21 * w[0] + l22 * w[1]), dr])
    if meas.qa is None:
        return Gs, dc
    ddq = _commanded_joint_acceleration(md["a"], meas.P, meas.dP, psi)
    spring = md["k_t"] * (meas.qa - meas.q) + md["b_t"] * (meas.dqa - meas.dq)
    wf, zf = g["wf"], g["zf"]
    motor = ddq + wf * wf * (meas.q + r - meas.qa) + 2.0 * zf * wf * (meas.dq + dr - meas.dqa)
    return spring + md["b"] * meas.dqa + md["m_a"] * motor, dc


# name: (law, size of the controller state)
LAWS = {"pid-joint": (_pid_joint, 2), "pid-op": (_pid_op, 2), "ctc": (_ctc, 2),
        "smc": (_smc, 0), "smc-bs": (_smc_bs, 0), "composite": (_composite, 4),
        "cascade": (_cascade, 4)}


@dataclasses.dataclass(frozen=True)
class Controller:
    """The law ``name`` on the nominal ``model`` (a parameter dict), ``sign`` for sgn."""

    name: str
    model: dict
    sign: str = "tanh"

    def __post_init__(self):
        if self.name not in LAWS:
            raise ValueError(f"unknown controller {self.name!r}; allowed: {', '.join(LAWS)}")
        if self.sign not in SIGNS:
            raise ValueError(f"unknown sign mode {self.sign!r}")

    @property
    def n_state(self):
        return LAWS[self.name][1]

    def force(self, gains, meas, ref, c):
        """(Gamma, d(controller state)/dt)."""
        return LAWS[self.name][0](self.model, self.sign, gains, meas, ref, c)


# --------------------------------------------------------------------------------------
# The closed loop
# --------------------------------------------------------------------------------------


def closed_loop_field(plant, controller, gains, reference):
    """``f(t, z)``: the closed loop on ``z = [plant state, controller state, 4 criteria]``.

    The criteria rates are ``|P_d - P|`` (the true pose, whatever the controller sees)
    and ``Gamma^2``. ``gains`` maps each gain name to its 2-vector.
    """
    nx, nc = plant.state_size, controller.n_state
    flat = {k: np.asarray(v, float).reshape(2) for k, v in gains.items()}
    column = {k: v[:, None] for k, v in flat.items()}

    def f(t, z):
        z = np.asarray(z, float)
        x, c = z[:nx], z[nx:nx + nc]
        ref = reference(t)
        gamma, dc = controller.force(flat if z.ndim == 1 else column, plant.measure(x), ref, c)
        err = ref[0] - plant.pose(x)
        return np.concatenate([plant.field(x, gamma), dc, np.abs(err), gamma * gamma])

    return f


def _single_valued(plant, controller):
    """The exact friction and the exact sign are set-valued at rest: use smooth, tanh."""
    if getattr(plant, "friction", None) == "exact":
        plant = dataclasses.replace(plant, friction="smooth")
    if controller.sign == "exact":
        controller = dataclasses.replace(controller, sign="tanh")
    return plant, controller


def equilibrium(plant, controller, gains, P0, *, tol=1e-9):
    """The closed loop at rest with the reference held at ``P0``, by ``fsolve``.

    Unknowns: the plant's positions and the controller state; equations: the plant's
    accelerations and the controller state's rates, all velocities zero. Started from the
    plant's own rest state. Returns ``(plant state, controller state)``.
    """
    rplant, rctrl = _single_valued(plant, controller)
    f = closed_loop_field(rplant, rctrl, gains, Hold(tuple(float(v) for v in P0)))
    n, nc = plant.n_pos, controller.n_state

    def residual(u):
        d = f(0.0, np.concatenate([u[:n], np.zeros(n), u[n:], np.zeros(4)]))
        return d[n:2 * n + nc]

    u0 = np.concatenate([plant.rest_state(P0)[:n], np.zeros(nc)])
    u, _, _, msg = fsolve(residual, u0, xtol=1e-14, full_output=True)
    worst = np.max(np.abs(residual(u)))
    if not worst <= tol:
        raise RuntimeError(f"closed-loop rest state not found (residual {worst:.2e}): {msg}")
    return np.concatenate([u[:n], np.zeros(n)]), u[n:]


# The failure events' names, in the order of failure_events (the library's failure reasons).
FAILURES = ("low_singularity", "high_singularity", "stroke")


def failure_events(plant):
    """``solve_ivp`` events for MODEL.md's failures: y <= y_min, y >= a - y_margin, stroke."""
    pr = plant.params

    def low(t, z):
        return plant.pose(z)[1] - pr["y_min"]

    def high(t, z):
        return (pr["a"] - pr["y_margin"]) - plant.pose(z)[1]

    def stroke(t, z):
        P = plant.pose(z)
        if plant.n_pos == 2:  # the rigid plant's carts sit at IGM(P); keep C real past y = a
            C = np.sqrt(max(pr["a"] ** 2 - P[1] ** 2, 0.0))
            q = np.array([P[0] - C, P[0] + C])
        else:
            q = plant.actuators(z)
        return pr["stroke"] - np.max(np.abs(q))

    for ev in (low, high, stroke):
        ev.terminal = True
        ev.direction = -1
    return [low, high, stroke]


def _pieces(f, z, t0, t1, breaks, evs, method, rtol, atol):
    """``z`` integrated over ``[t0, t1]`` in pieces split at ``breaks``, stopped at the first
    event of ``evs``. Returns ``(z, failure reason or "", time reached, nfev)``."""
    cuts = [t0] + [b for b in breaks if t0 < b < t1] + [t1]
    nfev = 0
    for a, b in zip(cuts[:-1], cuts[1:]):
        sol = solve_ivp(f, (a, b), z, method=method, rtol=rtol, atol=atol, events=evs)
        if sol.status not in (0, 1):
            raise RuntimeError(sol.message)
        z, nfev = sol.y[:, -1], nfev + sol.nfev
        if sol.status == 1:
            fired = [k for k, te in enumerate(sol.t_events) if len(te)]
            return z, FAILURES[fired[0]], float(sol.t[-1]), nfev
    return z, "", t1, nfev


def rollout(plant, controller, gains, reference, horizon, *, x0=None, c0=None,
            method="DOP853", rtol=1e-10, atol=1e-12, events=False):
    """One closed-loop run with ``solve_ivp`` over ``[0, horizon]``.

    ``x0``/``c0`` default to :func:`equilibrium`. The run is integrated in pieces split
    at the reference's breaks (the quintic's jerk jumps at ``move_time``); ``events``
    stops it at the located first failure. Returns a dict: ``iae``, ``isv``, ``failed``,
    ``reason`` (a name of :data:`FAILURES`, "" if none), ``t_end``, ``final`` (plant
    state), ``x0``, ``c0``, ``nfev``.
    """
    if x0 is None:
        x0, c0_eq = equilibrium(plant, controller, gains, reference.start)
        c0 = c0_eq if c0 is None else c0
    c0 = np.zeros(controller.n_state) if c0 is None else np.asarray(c0, float)
    x0 = np.asarray(x0, float)
    nx, nc = plant.state_size, controller.n_state
    f = closed_loop_field(plant, controller, gains, reference)
    evs = failure_events(plant) if events else None
    z, reason, t_end, nfev = _pieces(f, np.concatenate([x0, c0, np.zeros(4)]), 0.0, horizon,
                                     reference.breaks, evs, method, rtol, atol)
    crit = z[nx + nc:]
    return dict(iae=crit[:2], isv=crit[2:], failed=bool(reason), reason=reason, t_end=t_end,
                final=z[:nx], x0=x0, c0=c0, nfev=nfev)


def sampled_rollout(plant, controller, gains, reference, horizon, rate, *, x0, c0=None,
                    method="DOP853", rtol=1e-10, atol=1e-12, events=True, until=None):
    """One run with the controller sampled at ``rate`` Hz and its force held (zero-order hold).

    ``n = round(horizon * rate)`` samples at ``t_i = i h``, ``h = horizon / n``: at each the
    controller sees the measurement of the state, gives ``Gamma_i`` and its state's rate
    ``dc_i``; the plant and the criteria (``|P_d(t) - P|`` with the reference running on
    between samples, ``Gamma_i^2``) are integrated over ``[t_i, t_i + h]`` under the held
    ``Gamma_i``, and the controller state advances by forward Euler, ``c + h dc_i``.
    ``until`` stops the run there (on the same sample grid). Returns the dict of
    :func:`rollout` (``c0`` the final controller state).
    """
    n = int(round(horizon * rate))
    if n < 1:
        raise ValueError(f"sample rate {rate} Hz gives no sample over {horizon} s")
    h, nx = horizon / n, plant.state_size
    flat = {k: np.asarray(v, float).reshape(2) for k, v in gains.items()}
    c = np.zeros(controller.n_state) if c0 is None else np.asarray(c0, float)
    z = np.concatenate([np.asarray(x0, float), np.zeros(4)])
    evs = failure_events(plant) if events else None
    reason, t_end, nfev = "", horizon, 0
    stop = horizon if until is None else until
    for i in range(n):
        if i * h >= stop:
            break
        gamma, dc = controller.force(flat, plant.measure(z[:nx]), reference(i * h), c)

        def held(t, zz, gamma=gamma):
            err = reference(t)[0] - plant.pose(zz[:nx])
            return np.concatenate([plant.field(zz[:nx], gamma), np.abs(err), gamma * gamma])

        z, reason, t_end, k = _pieces(held, z, i * h, min((i + 1) * h, stop), reference.breaks,
                                      evs, method, rtol, atol)
        nfev += k
        if reason:
            break
        c = c + h * np.asarray(dc, float)
    return dict(iae=z[nx:nx + 2], isv=z[nx + 2:], failed=bool(reason), reason=reason,
                t_end=t_end, final=z[:nx], x0=np.asarray(x0, float), c0=c, nfev=nfev)
