"""Issue 13: the ``both`` measurement and the elastic-aware laws ``composite`` and ``cascade``.

* ``both``: what the controller receives equals what each encoder alone gives (the link
  fields those of ``link``, the motor fields ``motor``'s ``q, dq``), with the sensor model
  (quantisation and noise) too; the paper's laws see with ``both`` exactly what they see
  with ``link``.
* Degradation: without the motor encoders (``link``, the rigid plant) ``composite`` is
  ``ctc`` and ``cascade`` is its slow law.
* The closed-loop field of each new law against the independent NumPy reference model
  (``benchmarks/reference_model.py``) at random states, on every plant and measurement.
* Poles from the closed loop itself (``jax.jacfwd`` of the whole field at its rest state,
  not the design equations): on the rigid plant they are the design's to 1e-8 (distinct
  poles per axis, one a complex pair); on the elastic plant with ``both`` the slow ones lie
  near the design (singular perturbation: the fast joint loop is finite) and converge to it
  as the fast loop is made faster, and the library's eigenvalues equal the reference
  model's finite-difference ones.
* Whole rollouts against the reference model under SciPy at 1e-3 (short moves).
"""

from __future__ import annotations

import itertools
import zlib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import biglide_jax as bj
import reference_model as rm
from biglide_jax.sim._closedloop import ClosedLoop
from test_poles import matched  # the eigenvalue matcher the paper laws' pole tests use

PARAMS = bj.paper_params()
PD = PARAMS.as_dict()
NEW = ("composite", "cascade")
P_T1 = (-0.04, 0.025)
P_HIGH = (0.03, 0.06)
# Per axis: three distinct slow poles (x real, y a real pole and a complex pair), rad/s.
CUBIC_POLES = (np.array([-6.0, -10.0, -13.0]), np.array([-9.0, -7.0 + 5.0j, -7.0 - 5.0j]))
EPS = 0.05


def _state(plant, P0, rng, spread=2e-3, speed=0.05):
    x0 = np.asarray(plant.rest_state(jnp.asarray(P0)))
    n = plant.n_pos
    return np.concatenate([x0[:n] + rng.normal(0.0, spread, n), rng.normal(0.0, speed, n)])


# --------------------------------------------------------------------------------------
# the both measurement
# --------------------------------------------------------------------------------------
def test_both_equals_each_encoder_alone():
    rng = np.random.default_rng(0)
    plants = {m: bj.ElasticPlant(PARAMS, 0.3, measurement=m) for m in bj.MEASUREMENTS}
    assert set(bj.MEASUREMENTS) == {"link", "motor", "both"}
    for _ in range(3):
        x = jnp.asarray(_state(plants["link"], (0.01, 0.04), rng))
        b, li, mo = (plants[m].measure(x) for m in ("both", "link", "motor"))
        assert b.has_motor and not li.has_motor and not mo.has_motor
        for f in ("P", "dP", "q", "dq"):
            np.testing.assert_array_equal(np.asarray(getattr(b, f)), np.asarray(getattr(li, f)))
        np.testing.assert_array_equal(np.asarray(b.qa), np.asarray(mo.q))
        np.testing.assert_array_equal(np.asarray(b.dqa), np.asarray(mo.dq))
        np.testing.assert_array_equal(np.asarray(b.qa), np.asarray(x[0:2]))
    # with the sensor model: quantisation and noise on each encoder, each its own stream
    key = jax.random.PRNGKey(5)
    sensed = {m: bj.SensedPlant(p, quantum=1e-4, noise=3e-5, key=key) for m, p in plants.items()}
    x = jnp.asarray(_state(plants["link"], (0.0, 0.035), rng))
    for t in (0.0, 0.0123, 0.5):
        b, li, mo = (sensed[m].measure_at(t, x) for m in ("both", "link", "motor"))
        for f in ("P", "dP", "q", "dq"):
            np.testing.assert_array_equal(np.asarray(getattr(b, f)), np.asarray(getattr(li, f)))
        np.testing.assert_array_equal(np.asarray(b.qa), np.asarray(mo.q))
        np.testing.assert_array_equal(np.asarray(b.dqa), np.asarray(mo.dq))
        # the sensor acted on the motor encoders, and not with the link side's draws
        assert np.max(np.abs(np.asarray(b.qa) - np.asarray(x[0:2]))) > 0
        assert not np.allclose(np.asarray(b.qa) - np.asarray(x[0:2]),
                               np.asarray(b.q) - np.asarray(bj.igm(PARAMS, x[2:4])))


def test_paper_laws_see_both_as_link():
    rng = np.random.default_rng(1)
    link = bj.ElasticPlant(PARAMS, 0.2, measurement="link")
    both = bj.ElasticPlant(PARAMS, 0.2, measurement="both")
    traj = bj.Quintic((-0.02, 0.03), (0.02, 0.05), 0.5, 1.0)
    for name in bj.PAPER_CONTROLLERS:
        ctrl = bj.make_controller(name, PARAMS)
        g = ctrl.default_gains(10.0, jnp.asarray(traj.start))
        x = jnp.asarray(_state(link, traj.start, rng))
        c = jnp.asarray(rng.normal(0.0, 1e-3, ctrl.n_state))
        y = (x, c, jnp.zeros(4))
        a = ClosedLoop(link, ctrl, g, traj).vector_field(0.2, y)
        b = ClosedLoop(both, ctrl, g, traj).vector_field(0.2, y)
        for u, v in zip(a, b):
            np.testing.assert_array_equal(np.asarray(u), np.asarray(v))


def test_new_laws_degrade_without_motor_encoders():
    """With link measurement composite's force is ctc's (same kp, kd, ki) and cascade's is
    its slow law; with both they differ (the joint loop acts)."""
    rng = np.random.default_rng(2)
    link = bj.ElasticPlant(PARAMS, 0.0, measurement="link")
    both = bj.ElasticPlant(PARAMS, 0.0, measurement="both")
    ref = bj.RefSample(jnp.array([0.0, 0.04]), jnp.array([0.01, 0.0]), jnp.array([0.0, 0.1]))
    x = jnp.asarray(_state(link, (0.0, 0.04), rng))
    comp, ctc = bj.make_controller("composite", PARAMS), bj.make_controller("ctc", PARAMS)
    gc = comp.default_gains(10.0, jnp.array([0.0, 0.04]))
    gt = bj.CTCGains(kp=gc.kp, kd=gc.kd, ki=gc.ki)
    z = jnp.array([1e-3, -2e-3, 0.01, -0.02])
    Fc, dc = comp.force(gc, link.measure(x), ref, z)
    Ft, dt = ctc.force(gt, link.measure(x), ref, z[:2])
    np.testing.assert_allclose(np.asarray(Fc), np.asarray(Ft), rtol=1e-14, atol=1e-14)
    np.testing.assert_array_equal(np.asarray(dc)[:2], np.asarray(dt))
    Fb, _ = comp.force(gc, both.measure(x), ref, z)
    assert np.max(np.abs(np.asarray(Fb) - np.asarray(Ft))) > 1e-3
    casc = bj.make_controller("cascade", PARAMS)
    g = casc.default_gains(10.0, jnp.array([0.0, 0.04]))
    Fl, _ = casc.force(g, link.measure(x), ref, z)
    Fb, _ = casc.force(g, both.measure(x), ref, z)
    assert np.max(np.abs(np.asarray(Fb) - np.asarray(Fl))) > 1e-3


# --------------------------------------------------------------------------------------
# the closed-loop field against the reference model
# --------------------------------------------------------------------------------------
P06 = PARAMS.replace(zeta_t=0.6, b_t=bj.calibrate_damping(PARAMS, 0.6))
FIELD_PLANTS = {
    **{f"elastic-{fr}-{ms}": (bj.ElasticPlant(P06, 0.1, friction=fr, measurement=ms),
                              rm.ElasticPlant(P06.as_dict(), 0.1, friction=fr, measurement=ms))
       for fr, ms in (("smooth", "both"), ("exact", "both"), ("none", "both"),
                      ("smooth", "link"), ("smooth", "motor"))},
    "rigid": (bj.RigidPlant(PARAMS, 0.2), rm.RigidPlant(PD, 0.2)),
}
FIELD_CASES = list(itertools.product(FIELD_PLANTS, NEW))


@pytest.mark.parametrize("plant_name,name", FIELD_CASES, ids=[f"{p}-{c}" for p, c in FIELD_CASES])
def test_field_matches_reference_model(plant_name, name):
    lib_plant, ref_plant = FIELD_PLANTS[plant_name]
    rng = np.random.default_rng(zlib.crc32(f"{plant_name}/{name}".encode()))
    ctrl = bj.make_controller(name, PARAMS)
    traj, rtraj = bj.Quintic((-0.04, 0.025), (0.04, 0.03), 0.3, 0.4), rm.Quintic((-0.04, 0.025), (0.04, 0.03), 0.3)
    g = ctrl.default_gains(10.0, jnp.asarray(traj.start))
    g = g.replace(**{k: jnp.asarray(np.asarray(getattr(g, k)) * rng.uniform(0.7, 1.3, 2))
                     for k in g.KEYS})
    gd = {k: np.asarray(getattr(g, k), float) for k in g.KEYS}
    n, nc = lib_plant.state_size, ctrl.n_state
    X = np.stack([np.concatenate([_state(lib_plant, (-0.01, 0.03), rng), rng.normal(0, 0.05, nc),
                                  np.abs(rng.normal(0, 1, 4))]) for _ in range(16)])
    ts = rng.uniform(0.0, 0.4, 16)
    loop = ClosedLoop(lib_plant, ctrl, g, traj)

    @jax.jit
    def lib(t, z):
        dx, dc, dcost = loop.vector_field(t, (z[:n], z[n:n + nc], z[n + nc:]))
        return jnp.concatenate([dx, dc, dcost])

    got = np.stack([np.asarray(lib(t, jnp.asarray(z))) for t, z in zip(ts, X)])
    f = rm.closed_loop_field(ref_plant, rm.Controller(name, PD, "tanh"), gd, rtraj)
    want = np.stack([f(t, z) for t, z in zip(ts, X)])
    scale = np.max(np.abs(want), axis=0) + 1e-12
    np.testing.assert_allclose(got / scale, want / scale, rtol=0, atol=1e-9)


# --------------------------------------------------------------------------------------
# poles from the closed loop
# --------------------------------------------------------------------------------------
def _cubic(poles):
    c = np.real(np.poly(poles))
    return c[1], c[2], c[3]


def design_gains(name, ctrl, share=0.4):
    """Gains placing :data:`CUBIC_POLES` (slow) by the design equations of each law."""
    base = ctrl.default_gains(10.0, jnp.asarray(P_T1))
    c2, c1, c0 = (np.array(v) for v in zip(*(_cubic(p) for p in CUBIC_POLES)))
    if name == "composite":
        return base.replace(kp=jnp.asarray(c1), kd=jnp.asarray(c2), ki=jnp.asarray(c0))
    # cascade: s^3 + (K + be) s^2 + (K be + ka + 1) s + ka K; K a real root in (0, c2)
    K = np.array([min(r.real for r in np.roots([1.0, -a2, a1 - 1.0, -a0])
                      if abs(r.imag) < 1e-9 and 0 < r.real < a2) for a2, a1, a0 in zip(c2, c1, c0)])
    be = c2 - K
    return base.replace(k=jnp.asarray(K), beta=jnp.asarray((1 - share) * be),
                        gamma=jnp.asarray(share * be * EPS), eps=jnp.full(2, EPS),
                        ka=jnp.asarray(c0 / K))


def _loop_field(plant, ctrl, gains, P0, z):
    loop = ClosedLoop(plant, ctrl, gains, bj.Hold(P0))
    n = plant.state_size
    dx, dc, _ = loop.vector_field(0.0, (z[:n], z[n:], jnp.zeros(4)))
    return jnp.concatenate([dx, dc])


JACOBIAN = eqx.filter_jit(lambda plant, ctrl, gains, P0, z: jax.jacfwd(
    lambda u: _loop_field(plant, ctrl, gains, P0, u))(z))
EQUILIBRIUM = eqx.filter_jit(bj.equilibrium_state)


def closed_loop_eigenvalues(plant, ctrl, gains, P0):
    x, c, flag = EQUILIBRIUM(plant, ctrl, gains, jnp.asarray(P0))
    assert int(flag) == 0
    z = jnp.concatenate([x, c])
    A = np.asarray(JACOBIAN(plant, ctrl, gains, jnp.asarray(P0, dtype=float), z))
    return np.linalg.eigvals(A), np.asarray(z)


@pytest.mark.parametrize("name", NEW)
@pytest.mark.parametrize("P0", (P_T1, P_HIGH), ids=("T1-start", "high"))
def test_rigid_jacobian_poles_equal_design(name, P0):
    """On the rigid plant (no motor encoders: the slow law alone) the whole loop's
    eigenvalues are the design's slow poles, to 1e-8, and the deflection filter's pair at
    -k_t / b_t (its states drive nothing there)."""
    ctrl = bj.make_controller(name, PARAMS)
    g = design_gains(name, ctrl)
    want = np.asarray(ctrl.poles(g, jnp.asarray(P0)))
    matched(want.ravel(), np.concatenate(CUBIC_POLES), 1e-9)
    ev, _ = closed_loop_eigenvalues(bj.RigidPlant(PARAMS, 0.0), ctrl, g, P0)
    filt = -float(PARAMS.k_t) / float(PARAMS.b_t)
    matched(ev, np.concatenate([want.ravel(), [filt, filt]]), 1e-8)


def _faster(name, ctrl, g, factor):
    """The same slow gains with the fast joint loop's frequency times ``factor``."""
    if name == "cascade":
        return g.replace(wf=g.wf * factor)
    p = ctrl.model
    wf = factor * bj.FAST_RATIO * float(p.omega_r)
    return g.replace(kf=jnp.full(2, float(p.m_a) * wf**2 - float(p.k_t)),
                     kv=jnp.full(2, 2 * bj.FAST_DAMPING * wf * float(p.m_a) - float(p.b_t)))


def _slow_deviation(ev, want):
    """The slow eigenvalues (the len(want) of smallest modulus) against the design: the
    largest relative distance of a design pole to its nearest (matched) eigenvalue."""
    slow = sorted(ev, key=abs)[:want.size]
    got, worst = list(slow), 0.0
    for w in sorted(want.ravel(), key=lambda v: -abs(v)):
        j = int(np.argmin([abs(g_ - w) for g_ in got]))
        worst = max(worst, abs(got[j] - w) / abs(w))
        got.pop(j)
    return worst


# Where the default fast-loop rule (omega_f = 3 omega_r) leaves the slow poles of the
# distinct design set, as the largest relative distance (measured at both poses: composite
# 0.254, cascade 0.083 to 0.088; with the joint loop 4x faster 0.011 and 0.006).
SLOW_TOL = {"composite": 0.3, "cascade": 0.1}


@pytest.mark.parametrize("name", NEW)
def test_elastic_slow_poles_near_design_and_converge(name):
    """Elastic plant, ``both``, friction off, dm = 0, at T1's start: every eigenvalue of the
    closed loop is stable, the slow ones lie within SLOW_TOL of the design poles and move
    towards them (tenfold at least) as the joint loop is made 4x faster; the others (joint
    loop, deflection filter) are above the slow bound omega_r / 2."""
    ctrl = bj.make_controller(name, PARAMS)
    plant = bj.ElasticPlant(PARAMS, 0.0, friction="none", measurement="both")
    g = design_gains(name, ctrl)
    want = np.asarray(ctrl.poles(g, jnp.asarray(P_T1)))
    ev, _ = closed_loop_eigenvalues(plant, ctrl, g, P_T1)
    assert np.max(ev.real) < 0, ev
    d1 = _slow_deviation(ev, want)
    ev4, _ = closed_loop_eigenvalues(plant, ctrl, _faster(name, ctrl, g, 4.0), P_T1)
    d4 = _slow_deviation(ev4, want)
    assert d1 <= SLOW_TOL[name], (d1, sorted(ev, key=abs))
    assert d4 < 0.1 * d1 + 1e-6, (d1, d4)
    fast = sorted(ev, key=abs)[want.size:]
    assert min(abs(v) for v in fast) > 0.5 * float(PARAMS.omega_r), fast


@pytest.mark.parametrize("name", NEW)
def test_elastic_jacobian_equals_reference_model(name):
    """Elastic plant, ``both``, smooth friction, a payload: the library's Jacobian
    eigenvalues equal those of the NumPy model's finite-difference Jacobian at its own
    fsolve rest state."""
    p = PARAMS
    P0, dm = P_HIGH, 0.2
    ctrl = bj.make_controller(name, p)
    g = design_gains(name, ctrl)
    ev, z = closed_loop_eigenvalues(bj.ElasticPlant(p, dm, measurement="both"), ctrl, g, P0)
    ref_plant = rm.ElasticPlant(p.as_dict(), dm, measurement="both")
    rc = rm.Controller(name, PD, "tanh")
    gd = {k: np.asarray(getattr(g, k), float) for k in g.KEYS}
    x, c = rm.equilibrium(ref_plant, rc, gd, P0, tol=1e-10)
    np.testing.assert_allclose(z, np.concatenate([x, c]), rtol=1e-7, atol=1e-10)
    f = rm.closed_loop_field(ref_plant, rc, gd, rm.Hold(tuple(P0)))
    zr = np.concatenate([x, c])
    nz = zr.size
    cols = []
    for i in range(nz):
        h = 1e-6 * max(abs(zr[i]), 1e-2)
        e = np.zeros(nz)
        e[i] = h
        fp = f(0.0, np.concatenate([zr + e, np.zeros(4)]))[:nz]
        fm = f(0.0, np.concatenate([zr - e, np.zeros(4)]))[:nz]
        cols.append((fp - fm) / (2 * h))
    want = np.linalg.eigvals(np.stack(cols, 1))
    matched(ev, want, 1e-5, atol=1e-5 * np.max(np.abs(want)))


# --------------------------------------------------------------------------------------
# rollouts against the reference model
# --------------------------------------------------------------------------------------
SOLVER = bj.SolverConfig(rtol=1e-10, atol=1e-13, max_steps=100_000, differentiation="forward")
ROLLOUT = eqx.filter_jit(bj.rollout)
HORIZON = 0.3
MOVE = ((-0.02, 0.045), (0.02, 0.05), 0.2)
ROLL_CASES = [  # controller, plant, friction, measurement, sample rate, quantum, dm
    ("composite", "elastic", "smooth", "both", None, 0.0, 0.2),
    ("cascade", "elastic", "exact", "both", 250.0, 2e-5, 0.4),
    pytest.param(("cascade", "rigid", None, "link", None, 0.0, 0.4), marks=pytest.mark.slow),
]


@pytest.mark.parametrize("case", ROLL_CASES, ids=["-".join(str(v) for v in getattr(c, "values", (c,))[0][:5])
                                                  for c in ROLL_CASES])
def test_rollout_matches_reference_model(case):
    name, kind, friction, measurement, rate, quantum, dm = case
    ctrl = bj.make_controller(name, PARAMS)
    if kind == "rigid":
        lib, ref = bj.RigidPlant(PARAMS, dm), rm.RigidPlant(PD, dm)
    else:
        lib = bj.ElasticPlant(PARAMS, dm, friction=friction, measurement=measurement)
        ref = rm.ElasticPlant(PD, dm, friction=friction, measurement=measurement)
    if quantum:
        lib, ref = bj.SensedPlant(lib, quantum=quantum), rm.QuantisedPlant(ref, quantum)
    P0, P1, tm = MOVE
    g = ctrl.default_gains(10.0, jnp.asarray(P0))
    g = g.replace(**{k: jnp.asarray(np.asarray(getattr(g, k)) * (1.0 if k in ("eps", "zf") else np.array([0.9, 1.1])))
                     for k in g.KEYS})
    out = ROLLOUT(lib, ctrl, g, bj.Quintic(P0, P1, tm, HORIZON), start="rest", sample_rate=rate,
                  solver=SOLVER)
    gd = {k: np.asarray(getattr(g, k), float) for k in g.KEYS}
    rc = rm.Controller(name, PD, "tanh")
    kw = dict(x0=ref.rest_state(P0), c0=np.zeros(ctrl.n_state), method="DOP853", rtol=1e-10, atol=1e-13)
    traj = rm.Quintic(P0, P1, tm)
    want = (rm.rollout(ref, rc, gd, traj, HORIZON, events=True, **kw) if rate is None
            else rm.sampled_rollout(ref, rc, gd, traj, HORIZON, rate, events=True, **kw))
    assert not want["failed"] and int(out.failure) == 0, (want["reason"], bj.failure_reason(int(out.failure)))
    np.testing.assert_allclose(np.asarray(out.state0), want["x0"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(out.iae), want["iae"], rtol=1e-3, atol=1e-8)
    np.testing.assert_allclose(np.asarray(out.isv), want["isv"], rtol=1e-3)
    np.testing.assert_allclose(np.asarray(out.final_state), want["final"], rtol=1e-4, atol=1e-8)


# --------------------------------------------------------------------------------------
# the report's recommendation, on constructed rows
# --------------------------------------------------------------------------------------
def test_recommendation_picks_the_stable_controller_with_least_iae():
    from biglide_jax.studies._elastic_study import recommendation, section_lines

    def rows(c, iae, n_stable):
        out = []
        for k, t in enumerate(bj.PAPER_TRAJECTORIES):
            for dm in (0.0, 0.816):
                ok = dm == 0.0 or k < n_stable
                v = iae / 8 if ok else float("inf")
                out.append(dict(controller=c, trajectory=t, dm=dm, iae_x=v, iae_y=0.0, isv_1=1.0,
                                isv_2=1.0 if ok else float("inf"), stable=ok,
                                failure="" if ok else "low_singularity", t_end=2.0 if ok else 0.5))
        return out

    paper_e = rows("ctc", 0.001, 2) + rows("smc-bs", 0.5, 4)
    paper_r = rows("smc-bs", 0.02, 4)
    new_e = rows("composite", 0.0001, 1) + rows("cascade", 0.004, 4)
    pick, table, target = recommendation(paper_e, paper_r, new_e)
    assert pick == "cascade (both)"
    assert table["ctc (link)"][2] == 6 and table["composite (both)"][2] == 5
    assert target[0] == pytest.approx(0.02)
    sec = dict(rows_e=new_e, rows_r=new_e, sens=[], cap={"elastic": {}, "rigid": {}},
               cap_traj={"elastic": {}, "rigid": {}}, eig=[], figures=[])
    lines, _ = section_lines(PARAMS, sec, paper_e, paper_r)
    text = "\n".join(lines)
    assert "## Beyond the paper: elastic-aware control" in text
    assert "**Pick: `cascade`**" in text and "the target is met" in text
    # nothing stable on all eight: no pick
    assert recommendation(rows("ctc", 0.001, 2), paper_r, rows("cascade", 0.004, 3))[0] is None


# --------------------------------------------------------------------------------------
# the fixed-step batch driver runs the new laws as diffrax does
# --------------------------------------------------------------------------------------
# both in the slow run (29 s each; the driver composes the same ClosedLoop.field for every
# law, and is checked against diffrax by default for smc-bs in tests/test_fixedstep.py);
# both laws are compared with the NumPy reference model by default
@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) for n in NEW])
def test_batched_rollout_equals_vmapped_rollout(name):
    """``bj.batched_rollout`` (batch-last rows, fixed Tsit5 steps) against ``jax.vmap`` of
    ``bj.rollout`` with the same fixed-step solver, three gain sets, ``both`` and a payload."""
    plant = bj.ElasticPlant(PARAMS, 0.3, measurement="both")
    ctrl = bj.make_controller(name, PARAMS)
    traj = bj.Quintic((-0.04, 0.025), (0.04, 0.03), move_time=0.3, horizon=0.4)
    solver = bj.SolverConfig(solver="tsit5", dt=1e-3)
    g0 = ctrl.default_gains(10.0, traj.start)
    gains = bj.stack([g0.replace(**{k: getattr(g0, k) * s for k in ("kp", "kd", "k", "beta", "ka")
                                    if k in g0.KEYS}) for s in (0.9, 1.0, 1.1)])
    got = jax.tree.map(np.asarray, eqx.filter_jit(bj.batched_rollout)(plant, ctrl, gains, traj,
                                                                       solver=solver))

    def run(c, g_):
        return jax.vmap(lambda g: bj.rollout(plant, c, g, traj, solver=solver))(g_)

    want = jax.tree.map(np.asarray, eqx.filter_jit(run)(ctrl, gains))
    assert np.all(want.failure == 0)
    np.testing.assert_array_equal(got.failure, want.failure)
    for key in ("iae", "isv", "final_state"):
        a, b = getattr(got, key), getattr(want, key)
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * np.max(np.abs(b)), err_msg=key)


# --------------------------------------------------------------------------------------
# issue 13's target (slow: 24 rollouts, about 15 s alone)
# --------------------------------------------------------------------------------------
@pytest.mark.slow
def test_cascade_meets_the_target():
    """On the default elastic plant (damping ratio 0.3, ``both``) cascade is stable on
    T1-T4 at dm = 0 and 0.816 kg with a summed IAE no larger than the paper's smc-bs on the
    rigid plant at its default gains (measured: 6.43e-4 against 1.94e-2 m s)."""
    from biglide_jax.sim import criteria_rows, run_batch

    def total(kind, name, measurement):
        ctrl = bj.make_controller(name, PARAMS)
        members = [(t, dm) for t in bj.PAPER_TRAJECTORIES for dm in (0.0, float(PARAMS.dm_paper))]
        trajs = [bj.paper_trajectory(t) for t, _ in members]
        plants = [bj.make_plant(PARAMS, kind, dm, measurement=measurement) for _, dm in members]
        rows = criteria_rows(run_batch(plants, ctrl, [ctrl.default_gains(10.0, tr.start) for tr in trajs],
                                       trajs))
        return all(r["stable"] for r in rows), sum(r["iae_x"] + r["iae_y"] for r in rows)

    ok_ref, iae_ref = total("rigid", "smc-bs", "link")
    ok, iae = total("elastic", "cascade", "both")
    assert ok_ref and ok
    assert iae <= iae_ref, (iae, iae_ref)


@pytest.mark.slow  # 25 s
def test_cascade_holds_the_payload_on_a_move_outside_t1_t4():
    """Issue 13's check: ``biglide simulate --controller cascade --plant elastic --measure
    both --dm 0.816`` on a move that is not T1-T4 (from near the low singularity to near
    the high one) stays stable, as the design claims."""
    r = bj.simulate("cascade", bj.Quintic((0.0, 0.02), (0.0, 0.065), 0.8, 2.0), plant="elastic",
                    measurement="both", dm=0.816)
    assert r.stable, r.failure
    assert sum(r.criteria()[k] for k in ("iae_x", "iae_y")) < 1e-3
