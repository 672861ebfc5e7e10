"""The fixed-step batch driver (``bj.batched_rollout``) against the per-member closed loop.

* The closed-loop field on batch-last rows (a ``(n, B)`` state, plants, gains and
  references batched along their leading axis) equals ``ClosedLoop.vector_field`` of each
  member alone, for every plant, friction law, measurement, controller, sign mode and
  reference kind, at random states (the physics itself is checked against the
  independent NumPy model in ``tests/test_reference_field.py``).
* ``batched_rollout`` equals ``jax.vmap(rollout)`` with the same fixed-step solver:
  criteria, final states, failure bits and failure times, members batched along any of
  plant, gains and trajectory, a failing member next to a stable one, the generic
  (unfused) fallback, a horizon that is not a multiple of the step, ``max_steps``.
* Its gradients with respect to the gains, reverse and forward mode, equal those of the
  diffrax rollout; float32 runs and stays close.
"""

from __future__ import annotations

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import biglide_jax as bj
import biglide_jax.sim._adjoint as adjoint_module
from biglide_jax.sim._closedloop import ClosedLoop

PARAMS = bj.paper_params()
P06 = PARAMS.replace(zeta_t=0.6, b_t=bj.calibrate_damping(PARAMS, 0.6))
SHORT = bj.Quintic((-0.04, 0.025), (0.04, 0.03), move_time=0.3, horizon=0.4)
FIXED = bj.SolverConfig(solver="tsit5", dt=1e-3)


def _plants():
    yield "elastic-smooth-link", bj.ElasticPlant(P06, 0.1)
    yield "elastic-smooth-motor", bj.ElasticPlant(P06, 0.1, measurement="motor")
    yield "elastic-exact-link", bj.ElasticPlant(P06, 0.0, friction="exact")
    yield "elastic-none-motor", bj.ElasticPlant(P06, 0.0, friction="none", measurement="motor")
    yield "rigid", bj.RigidPlant(PARAMS, 0.2)


PLANTS = dict(_plants())
SIGNED = {"smc", "smc-bs"}
CASES = [(pn, cn, s) for pn, cn in itertools.product(PLANTS, bj.PAPER_CONTROLLERS)
         for s in (("tanh", "sat", "exact") if cn in SIGNED else ("tanh",))]


def _random_states(plant, ctrl, n, key):
    """States around the rest state at a T1-like pose, velocities of a real motion."""
    x0 = np.asarray(plant.rest_state(jnp.array([-0.01, 0.03])))
    rng = np.random.default_rng(key)
    npos = plant.n_pos
    pos = x0[:npos] + rng.normal(0.0, 2e-3, (n, npos))
    vel = rng.normal(0.0, 0.05, (n, npos))
    vel[: n // 4] *= 1e-3  # near the friction's stick band too
    c = rng.normal(0.0, 1e-3, (n, ctrl.n_state))
    cost = np.abs(rng.normal(0.0, 1.0, (n, 4)))
    return np.concatenate([pos, vel, c, cost], 1)


@pytest.mark.parametrize("case", CASES, ids=["-".join(c) for c in CASES])
@pytest.mark.parametrize("traj", ["quintic", "hold"])
def test_batch_last_field_equals_member_field(case, traj):
    pname, cname, sign = case
    ctrl = bj.make_controller(cname, PARAMS, sign=sign)
    n = 16
    base = PLANTS[pname]
    # every member its own payload, gains and reference: the batch-last constants must
    # broadcast member by member
    plants = bj.stack([eqx.tree_at(lambda p: p.dm, base, base.dm + 0.01 * i) for i in range(n)])
    shift = [np.array([1e-3 * i, -5e-4 * i]) for i in range(n)]
    if traj == "quintic":
        trs = bj.stack([bj.Quintic(SHORT.P0 + d, SHORT.P1 - d, 0.3 + 0.01 * i, horizon=0.4)
                        for i, d in enumerate(shift)])
    else:
        trs = bj.stack([bj.Hold(np.array([0.01, 0.035]) + d, horizon=0.4) for d in shift])
    g0 = ctrl.default_gains(10.0, SHORT.start)
    gains = bj.stack([g0.replace(**{k: getattr(g0, k) * jnp.array([1.0 + 0.02 * i, 1.0 - 0.01 * i])
                                    for k in g0.KEYS}) for i in range(n)])
    Z = _random_states(base, ctrl, n, CASES.index(case))
    nx, nc = base.state_size, ctrl.n_state
    for t in (0.0, 0.1234, 0.35):
        def member(pl, g, tr, z):
            dx, dc, dcost = bj.ClosedLoop(pl, ctrl, g, tr).vector_field(
                t, (z[:nx], z[nx:nx + nc], z[nx + nc:]))
            return jnp.concatenate([dx, dc, dcost])

        # Op by op: compiled, every case and time was a program of its own (1.9 s a
        # case), eager it takes 0.25 s; the two fields' equations are compared here, not
        # XLA's fusions of them.
        with jax.disable_jit():
            want = np.asarray(jax.vmap(member)(plants, gains, trs, jnp.asarray(Z)))
        loop = bj.ClosedLoop(plants, ctrl, gains, trs)
        rows = tuple(jnp.asarray(Z[:, i]) for i in range(Z.shape[1]))
        dx, dc, dcost = loop.field(loop.prepare(), t, rows[:nx], rows[nx:nx + nc])
        got = np.stack([np.broadcast_to(np.asarray(v), (n,)) for v in dx + dc + dcost], 1)
        scale = np.max(np.abs(want), axis=0) + 1e-300
        np.testing.assert_array_less(np.abs(got - want) / scale, 1e-12, err_msg=f"t={t}")


def _vmap_rollout(plant, ctrl, gains, traj, axes, solver, start="equilibrium", layout="arrays"):
    # The controller is an argument, as in batched_rollout, not a closed-over constant:
    # XLA would fold its model's constants and round them differently.
    def run(c, pl_, g_, tr_):
        def one(pl, g, tr):
            return bj.rollout(pl, c, g, tr, solver=solver, start=start, layout=layout)

        return jax.vmap(one, in_axes=axes)(pl_, g_, tr_)

    return jax.tree.map(np.asarray, eqx.filter_jit(run)(ctrl, plant, gains, traj))


def _assert_same(got, want, rtol=1e-9, t_atol=0.0):
    got = jax.tree.map(np.asarray, got)
    np.testing.assert_array_equal(got.failure, want.failure)
    np.testing.assert_allclose(got.t_end, want.t_end, rtol=1e-12, atol=t_atol)
    np.testing.assert_allclose(got.state0, want.state0, rtol=0, atol=1e-14)
    for key in ("iae", "isv", "final_state"):
        a, b = getattr(got, key), getattr(want, key)
        np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * np.max(np.abs(b)), err_msg=key)


def _gain_set(ctrl, traj, n):
    g = ctrl.default_gains(10.0, traj.start)
    scale = np.linspace(0.9, 1.1, n)
    return bj.stack([g.replace(**{k: getattr(g, k) * s for k in g.KEYS if k != "eps"})
                     for s in scale])


# smc-bs by default; ctc (the model-based field of pid-op and smc-bs, run on the fixed-step
# driver in test_engine.py) and pid-joint (the joint-level laws, checked against the NumPy
# reference model in test_reference_loops.py) in the slow run: the default run stays under
# 10 minutes on 2 cores
@pytest.mark.parametrize("cname", ["smc-bs", pytest.param("ctc", marks=pytest.mark.slow),
                                   pytest.param("pid-joint", marks=pytest.mark.slow)])
def test_batched_rollout_equals_vmapped_rollout(cname):
    plant = bj.ElasticPlant(P06, 0.0)
    ctrl = bj.make_controller(cname, PARAMS)
    gains = _gain_set(ctrl, SHORT, 3)
    got = eqx.filter_jit(bj.batched_rollout)(plant, ctrl, gains, SHORT, solver=FIXED)
    want = _vmap_rollout(plant, ctrl, gains, SHORT, (None, 0, None), FIXED)
    assert np.all(want.failure == 0)
    _assert_same(got, want)


def test_batched_over_plants_and_trajectories_rk4():
    ctrl = bj.make_controller("smc", PARAMS)
    plants = bj.stack([bj.ElasticPlant(P06, dm) for dm in (0.0, 0.05, 0.1)])
    trajs = bj.stack([bj.Quintic((-0.04, 0.025), (x, 0.03), 0.3, 0.4) for x in (0.0, 0.02, 0.04)])
    g = ctrl.default_gains(10.0, SHORT.start)
    cfg = bj.SolverConfig(solver="rk4", dt=1e-3)
    got = eqx.filter_jit(bj.batched_rollout)(plants, ctrl, g, trajs, in_axes=(0, None, 0), solver=cfg)
    want = _vmap_rollout(plants, ctrl, g, trajs, (0, None, 0), cfg)
    _assert_same(got, want)


def test_failing_member_is_flagged_like_rollout():
    """ctc with the paper's payload from rest falls into the low singularity; the stable
    member next to it is untouched. Both drivers locate the failure at the crossing, each
    on its own interpolant (the fixed-step one on the step's cubic Hermite, diffrax's by a
    root-find on its dense output backwards from the step's end): they agree to 1e-9 s,
    and the criteria until failure to 1e-4 (the part of the last step before the crossing
    is integrated by each driver's own method)."""
    plants = bj.stack([bj.RigidPlant(PARAMS, dm) for dm in (0.0, 0.816)])
    ctrl = bj.make_controller("ctc", PARAMS)
    traj = bj.paper_trajectory("T1", horizon=0.6)
    g = ctrl.default_gains(10.0, traj.start)
    got = eqx.filter_jit(bj.batched_rollout)(plants, ctrl, g, traj, in_axes=(0, None, None),
                                             solver=FIXED, start="rest")
    want = _vmap_rollout(plants, ctrl, g, traj, (0, None, None), FIXED, start="rest")
    assert want.failure[0] == 0 and want.failure[1] != 0
    got = jax.tree.map(np.asarray, got)
    np.testing.assert_array_equal(got.failure, want.failure)
    assert got.t_end[0] == want.t_end[0]
    for key in ("iae", "isv", "final_state"):  # the stable member, as _assert_same does
        a, b = getattr(got, key), getattr(want, key)
        np.testing.assert_allclose(a[0], b[0], rtol=1e-9, atol=1e-9 * np.max(np.abs(b)), err_msg=key)
    np.testing.assert_allclose(got.t_end[1], want.t_end[1], rtol=0, atol=1e-9)
    for key in ("iae", "isv"):
        np.testing.assert_allclose(getattr(got, key)[1], getattr(want, key)[1], rtol=1e-4, err_msg=key)


@pytest.mark.slow  # 22 s
def test_partial_last_step_and_max_steps():
    plant = bj.RigidPlant(PARAMS, 0.1)
    ctrl = bj.make_controller("smc-bs", PARAMS)
    traj = bj.Quintic((-0.04, 0.025), (0.04, 0.03), move_time=0.3, horizon=0.3455)
    gains = _gain_set(ctrl, traj, 2)
    cfg = bj.SolverConfig(solver="rk4", dt=1e-3)
    got = eqx.filter_jit(bj.batched_rollout)(plant, ctrl, gains, traj, solver=cfg)
    want = _vmap_rollout(plant, ctrl, gains, traj, (None, 0, None), cfg)
    _assert_same(got, want)
    short = bj.SolverConfig(solver="rk4", dt=1e-3, max_steps=100)
    got = jax.tree.map(np.asarray, eqx.filter_jit(bj.batched_rollout)(plant, ctrl, gains, traj,
                                                                      solver=short))
    want = _vmap_rollout(plant, ctrl, gains, traj, (None, 0, None), short)
    assert np.all(want.failure & 16)
    np.testing.assert_array_equal(got.failure, want.failure)
    assert np.all(got.failure & 16)
    np.testing.assert_allclose(got.t_end, want.t_end, rtol=1e-9)


@pytest.mark.slow  # 13-16 s; a Path's rows are the same code under diffrax (test_trajectories.py)
def test_path_reference_in_the_driver():
    """A Path reference (a user's function of time) in the batch-last driver: the same
    rollout as diffrax's."""
    plant = bj.ElasticPlant(P06, 0.0)
    ctrl = bj.make_controller("smc-bs", PARAMS)
    traj = bj.Path(lambda t: jnp.stack([-0.04 + 0.1 * t, 0.025 + 0.01 * t]), horizon=0.3)
    gains = _gain_set(ctrl, SHORT, 2)
    got = eqx.filter_jit(bj.batched_rollout)(plant, ctrl, gains, traj, solver=FIXED)
    want = _vmap_rollout(plant, ctrl, gains, traj, (None, 0, None), FIXED)
    _assert_same(got, want)


@pytest.mark.slow  # 18 s; a dispatch to vmapped_rollout, whose own tests run by default
def test_adaptive_solver_falls_back_to_vmap():
    plant = bj.RigidPlant(PARAMS, 0.1)
    ctrl = bj.make_controller("smc-bs", PARAMS)
    gains = _gain_set(ctrl, SHORT, 2)
    cfg = bj.SolverConfig()
    got = eqx.filter_jit(bj.batched_rollout)(plant, ctrl, gains, SHORT, solver=cfg)
    # two members: the state as arrays, as vmapped_rollout carries it below 640 members
    want = _vmap_rollout(plant, ctrl, gains, SHORT, (None, 0, None), cfg)
    _assert_same(got, want, rtol=1e-12)


# slow (44 s for reverse mode, 10 s more for forward): the default run checks the driver's
# gradient as the tuner takes it (the continuous adjoint, against the adaptive gradient,
# tests/test_tuning.py) and the adaptive gradient against finite differences
@pytest.mark.slow
@pytest.mark.parametrize("mode", ["rev", "fwd"])
def test_gradients_equal_diffrax_rollout_gradients(mode):
    plant = bj.ElasticPlant(P06, 0.0)
    ctrl = bj.make_controller("smc-bs", PARAMS)
    g = ctrl.default_gains(10.0, SHORT.start)
    keys = g.KEYS

    def unflat(v):
        return g.replace(**{k: v[2 * i:2 * i + 2] for i, k in enumerate(keys)})

    v0 = jnp.concatenate([getattr(g, k) for k in keys])

    def fast(v):
        gb = jax.tree.map(lambda x: x[None], unflat(v))
        r = bj.batched_rollout(plant, ctrl, gb, SHORT, solver=FIXED)
        return jnp.sum(r.iae) + 1e-3 * jnp.sum(r.isv)

    def slow(v):
        r = bj.rollout(plant, ctrl, unflat(v), SHORT, solver=FIXED)
        return jnp.sum(r.iae) + 1e-3 * jnp.sum(r.isv)

    got = np.asarray(jax.jit(jax.grad(fast) if mode == "rev" else jax.jacfwd(fast))(v0))
    ref = np.asarray(jax.jit(jax.grad(slow))(v0))
    scale = np.max(np.abs(ref))
    np.testing.assert_allclose(got, ref, rtol=1e-7, atol=1e-9 * scale)


def _adjoint_problem(kind):
    if kind == "elastic":
        # Without friction: the smooth friction law's slope at v = 0 (time constant
        # m_a v_eps / Gfc = 2 ms) is not resolved by 1-2 ms steps at each velocity reversal,
        # so there neither gradient has converged (both do below 0.25 ms; measured).
        plant, traj = bj.ElasticPlant(P06, 0.0, friction="none"), SHORT
    else:  # the modular (unfused) field: a Path reference
        plant = bj.RigidPlant(PARAMS, 0.2)
        traj = bj.Path(lambda t: jnp.stack([-0.04 + 0.1 * t, 0.025 + 0.01 * t]), horizon=0.3)
    ctrl = bj.make_controller("smc-bs", PARAMS)
    # A boundary layer ten times the default width (gamma/eps = 80 1/s): with the default
    # 800 1/s the layer's time constant is about one step and the sensitivities to eps
    # converge only below 0.25 ms, for either adjoint (measured; see BENCHMARKS.md).
    g = ctrl.default_gains(10.0, SHORT.start)
    g = g.replace(eps=10.0 * g.eps)
    v0 = jnp.concatenate([getattr(g, k) for k in g.KEYS])
    # three gain sets; the third fails part-way (elastic: K and beta x 20 excite the joint
    # resonance; rigid: K and beta x 0.02 without switching cannot hold the payload)
    bad = v0.at[0:4].multiply(20.0) if kind == "elastic" else v0.at[0:4].multiply(0.02).at[4:6].set(0.0)
    V = jnp.stack([v0, v0 * 1.1, bad])

    def J(V, adjoint, dt=1e-3):
        gb = g.replace(**{k: V[:, 2 * i:2 * i + 2] for i, k in enumerate(g.KEYS)})
        r = bj.batched_rollout(plant, ctrl, gb, traj, solver=bj.SolverConfig(solver="tsit5", dt=dt),
                               adjoint=adjoint)
        # ISV: a smooth integrand. The IAE's |e| has a kink at every zero crossing of e,
        # where the continuous adjoint's quadrature is first order (the discrete scheme's
        # exact derivative is not): their IAE gradients agree to O(h) only.
        return jnp.sum(r.isv, -1), r.failure

    return J, V


@pytest.mark.parametrize("kind", [pytest.param("elastic", marks=pytest.mark.slow),
                                  pytest.param("elastic-order", marks=pytest.mark.slow),
                                  pytest.param("rigid-path", marks=pytest.mark.slow)])
def test_adjoints_agree(kind):
    """"store" and "checkpoint" are the same derivative of the discrete scheme; the
    continuous adjoint approaches it as the step shrinks (O(h^4): "elastic-order"), member
    by member, also for a member that fails part-way; the failing member does not touch
    the others ("rigid-path")."""
    order = kind == "elastic-order"
    kind = "elastic" if order else kind
    J, V = _adjoint_problem(kind)
    fails = np.asarray(J(V, "checkpoint")[1])
    assert list(fails != 0) == [False, False, True]

    def grad(adjoint, dt, W=V):
        return np.asarray(jax.jit(jax.grad(lambda W: jnp.sum(J(W, adjoint, dt)[0])))(W))

    dts = (2e-3, 1e-3) if order else (1e-3,)
    errs = []
    for dt in dts:
        disc, cont = grad("checkpoint", dt), grad("continuous", dt)
        assert np.all(np.isfinite(disc)) and np.all(np.max(np.abs(disc), axis=1) > 0)
        assert np.all(np.isfinite(cont))
        errs.append(np.linalg.norm(cont - disc, axis=1) / np.linalg.norm(disc, axis=1))
    assert np.all(errs[-1] < 1e-3) and np.all(errs[-1][:2] < 1e-6)
    if order:
        # fourth order: halving the step divides the difference by about 16 (measured 12-30)
        assert np.all(errs[1] < errs[0] / 8)
    elif kind != "elastic":  # (in a slow variant, to keep the default suite short)
        np.testing.assert_allclose(grad("store", 1e-3), disc, rtol=1e-10,
                                   atol=1e-14 * np.max(np.abs(disc)))
        alone = grad("continuous", 1e-3, V[:2])
        np.testing.assert_allclose(alone, cont[:2], rtol=1e-12, atol=1e-14 * np.max(np.abs(alone)))
    with pytest.raises(bj.ConfigError, match="adjoint"):
        J(V, "backwards")


@pytest.mark.slow  # 42 s; the continuous adjoint is checked against diffrax by default
def test_continuous_adjoint_jacobian_and_transpose_paths_agree(monkeypatch):
    """The two implementations of the continuous adjoint (explicit df/dZ for small batches,
    transposes of the field above ``_JACOBIAN_MAX_BATCH``) compute the same scheme: equal
    to rounding, for per-member gains and a shared plant coefficient (the payload), with
    a member that fails part-way, and neither leaks the failure into the others."""
    ctrl = bj.make_controller("smc-bs", PARAMS)
    g = ctrl.default_gains(10.0, SHORT.start)
    v0 = jnp.concatenate([getattr(g, k) for k in g.KEYS])
    V = jnp.stack([v0, v0 * 1.1, v0.at[0:4].multiply(20.0)])

    def J(V, dm):
        gb = g.replace(**{k: V[:, 2 * i:2 * i + 2] for i, k in enumerate(g.KEYS)})
        r = bj.batched_rollout(bj.ElasticPlant(P06, dm), ctrl, gb, SHORT,
                               solver=bj.SolverConfig(solver="tsit5", dt=2e-3), adjoint="continuous")
        return jnp.sum(r.iae) + 1e-3 * jnp.sum(r.isv), r.failure

    grads, fns = {}, {}
    for limit in (0, 100):
        monkeypatch.setattr(adjoint_module, "_JACOBIAN_MAX_BATCH", limit)
        fns[limit] = jax.jit(jax.grad(J, argnums=(0, 1), has_aux=True))  # traced on first call
        grads[limit], fails = jax.tree.map(np.asarray, fns[limit](V, 0.05))
        assert list(fails != 0) == [False, False, True]
    for a, b in zip(grads[0], grads[100]):
        assert np.all(np.isfinite(a)) and np.max(np.abs(a)) > 0
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12 * np.max(np.abs(a)))
    # The failing member does not touch the others: another failing third member (same
    # compiled program) leaves their gradients as they were.
    for limit, fn in fns.items():
        (other, _), fails = jax.tree.map(np.asarray, fn(V.at[2].set(v0.at[0:4].multiply(30.0)), 0.05))
        assert fails[2] != 0
        np.testing.assert_allclose(other[:2], grads[limit][0][:2], rtol=1e-12, atol=0)


@pytest.mark.slow  # 16 s; float32 on this driver runs by default under the engine, against the reference (test_engine.py)
def test_float32_runs_and_stays_close():
    plant = bj.ElasticPlant(P06, 0.0)
    ctrl = bj.make_controller("smc-bs", PARAMS)
    gains = _gain_set(ctrl, SHORT, 2)
    cfg = bj.SolverConfig(solver="rk4", dt=1e-3)
    r32 = jax.tree.map(np.asarray, eqx.filter_jit(bj.batched_rollout)(
        plant, ctrl, gains, SHORT, solver=cfg, dtype=jnp.float32))
    r64 = jax.tree.map(np.asarray, eqx.filter_jit(bj.batched_rollout)(plant, ctrl, gains, SHORT,
                                                                      solver=cfg))
    assert np.all(r32.failure == 0)
    np.testing.assert_allclose(r32.isv, r64.isv, rtol=1e-3)
    np.testing.assert_allclose(r32.iae[:, 0], r64.iae[:, 0], rtol=2e-2)


@pytest.mark.slow  # the engine's padding is checked by default (tests/test_engine.py)
def test_batch_runner_pads_and_reuses_chunks():
    plant = bj.ElasticPlant(P06, 0.0)
    ctrl = bj.make_controller("smc-bs", PARAMS)
    gains = _gain_set(ctrl, SHORT, 5)
    runner = bj.BatchRunner(ctrl, solver=FIXED, sizes=(1, 4))
    assert runner.chunk_size(1) == 1 and runner.chunk_size(3) == 4 * len(runner.devices)
    out = runner(plant, gains, SHORT)  # 5 members: chunks of 4 (x devices), padded
    want = _vmap_rollout(plant, ctrl, gains, SHORT, (None, 0, None), FIXED)
    assert out["iae"].shape == (5, 2)
    np.testing.assert_allclose(out["iae"], want.iae, rtol=1e-9)
    np.testing.assert_array_equal(out["failure"], want.failure)
    one = runner(plant, jax.tree.map(lambda x: x[:1], gains), SHORT)
    np.testing.assert_allclose(one["iae"], want.iae[:1], rtol=1e-9)


def test_in_axes_are_checked():
    ctrl = bj.make_controller("smc-bs", PARAMS)
    g = ctrl.default_gains(10.0, SHORT.start)
    with pytest.raises(bj.ConfigError):
        bj.batched_rollout(bj.RigidPlant(PARAMS), ctrl, g, SHORT, in_axes=(None, None, None),
                           solver=FIXED)
    with pytest.raises(bj.ConfigError):
        bj.batched_rollout(bj.RigidPlant(PARAMS), ctrl, g, SHORT, in_axes=(1, 0, None),
                           solver=FIXED)
