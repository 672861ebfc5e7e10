"""The batch-last adaptive driver (the fast engine's fallback), against the converged
reference: every member within the accuracy contract, its failure bits and time too;
lanes independent of each other bit for bit; a member out of steps flagged alone."""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np
import pytest

import biglide_jax as bj
from biglide_jax._errors import ConfigError
from biglide_jax._failure import FLAG_SOLVER
from biglide_jax.sim._engine import FALLBACK, AccuracyContract, Engine, _start_members
from biglide_jax.sim._lanes import integrate_adaptive

PARAMS = bj.paper_params()
P06 = PARAMS.replace(zeta_t=0.6, b_t=bj.calibrate_damping(PARAMS, 0.6))
TIGHT = bj.SolverConfig(rtol=1e-10, atol=1e-13, max_steps=400000)
CONTRACT = AccuracyContract()
T1 = bj.paper_trajectory("T1")
T3 = bj.paper_trajectory("T3")

_start = eqx.filter_jit(_start_members)
_adaptive = eqx.filter_jit(integrate_adaptive)


def _lanes(plants, ctrl, gains, trajs, start="equilibrium", **settings):
    args = (bj.stack(plants), ctrl, bj.stack(gains), bj.stack(trajs))
    x0, c0, f0 = _start(args[0], ctrl, args[2], args[3], start=start)
    settings = dict(dict(rtol=FALLBACK.rtol, atol=FALLBACK.atol), **settings)
    out = jax.tree.map(np.asarray, _adaptive(args[0], ctrl, args[2], args[3], x0, c0, f0,
                                             **settings))
    return out, args


def _assert_meets_contract(out, ref, label):
    assert np.array_equal(out.failure, ref["failure"]), (label, out.failure, ref["failure"])
    np.testing.assert_allclose(out.t_end, ref["t_end"], rtol=0, atol=CONTRACT.t_tol, err_msg=label)
    got = np.concatenate([out.iae, out.isv], axis=1)
    want = np.concatenate([ref["iae"], ref["isv"]], axis=1)
    bad = np.abs(got - want) > CONTRACT.rtol * np.abs(want) + CONTRACT.floors()
    assert not bad.any(), (label, np.argwhere(bad), got[bad], want[bad])


@pytest.fixture(scope="module")
def elastic_batch():
    """smc-bs on the elastic plant: easy, stiff (a boundary layer of 4,000 1/s), at the
    pole bound, loaded, and two that fail (the default joint damping ratio 0.3; and a
    payload past the one the gains can hold)."""
    ctrl = bj.make_controller("smc-bs", PARAMS)
    g0 = ctrl.default_gains(10.0, T1.start)
    stiff = eqx.tree_at(lambda g: (g.gamma, g.eps), g0, (g0.gamma * 0 + 200.0, g0.eps * 0 + 0.05))
    bound = ctrl.default_gains(float(ctrl.model.omega_r) / 2, T3.start)
    members = [(bj.ElasticPlant(P06, 0.0), g0, T1), (bj.ElasticPlant(P06, 0.0), stiff, T1),
               (bj.ElasticPlant(P06, 0.0), bound, T3), (bj.ElasticPlant(P06, 0.816), g0, T1),
               (bj.ElasticPlant(PARAMS, 0.0), g0, T1), (bj.ElasticPlant(PARAMS, 0.816), g0, T3)]
    plants, gains, trajs = ([m[i] for m in members] for i in range(3))
    out, args = _lanes(plants, ctrl, gains, trajs)
    ref = bj.run_stacked(*args, solver=TIGHT)
    return out, ref, members


def test_the_elastic_batch_meets_the_contract(elastic_batch):
    out, ref, _ = elastic_batch
    _assert_meets_contract(out, ref, "smc-bs elastic")
    # the batch holds both kinds, so the comparison above saw failure times too
    assert (out.failure[:4] == 0).all() and (out.failure[4:] != 0).all()


def test_the_rigid_plant_meets_the_contract():
    # a computed-torque run whose IAE is at solver-noise level (unloaded), a loaded one,
    # and a move that leaves the workspace (the failure case of test_failure_time.py)
    ctrl = bj.make_controller("ctc", PARAMS)
    g = ctrl.default_gains(10.0, T1.start)
    move = bj.Quintic((-0.03, 0.035), (0.02, 0.05), 1.0, 2.0)
    gm = ctrl.default_gains(10.0, move.start)
    plants = [bj.RigidPlant(PARAMS, 0.0), bj.RigidPlant(PARAMS, 0.816), bj.RigidPlant(PARAMS, 0.2)]
    out, args = _lanes(plants, ctrl, [g, g, gm], [T1, T1, move], start="rest")
    ref = bj.run_stacked(*args, start="rest", solver=TIGHT)
    _assert_meets_contract(out, ref, "ctc rigid")


def test_a_failure_is_located_at_the_crossing():
    # ctc, damping ratio 0.6, dm 0.2, the move (-0.03, 0.035) -> (0.02, 0.05): SciPy and
    # MuJoCo put the crossing at 0.34348 s (tests/test_failure_time.py)
    ctrl = bj.make_controller("ctc", PARAMS)
    move = bj.Quintic((-0.03, 0.035), (0.02, 0.05), 1.0, 2.0)
    g = ctrl.default_gains(10.0, move.start)
    out, _ = _lanes([bj.ElasticPlant(P06, 0.2)] * 2, ctrl, [g, g], [move, move], start="rest")
    assert out.failure[0] == 1
    assert abs(out.t_end[0] - 0.34348) < 1e-5


def test_a_member_does_not_depend_on_its_lane_or_its_call_mates(elastic_batch):
    # every operation is elementwise along the lanes; the loop runs until the slowest lane
    # stops, and a stopped lane is frozen: 16 members on 16 lanes (the same member first
    # and last of the first eight, others in other lanes than in the fixture's call) and
    # the same 16 queued on 8 lanes (each lane taking the next member when its own stops)
    # give the same numbers bit for bit (the engine's calls of the fallback have 8 or 128
    # lanes, its queues 8 or 512 members; two calls, not three: each compiles a program
    # of its own, about 10 s of the suite). The calls have a multiple of 8
    # lanes, as every call of the engine does: in a call of 6, XLA's CPU code rounds lanes 4 and 5 differently
    # (member 3 in lanes 0 and 5: IAE_x 4.5948610e-05 against 4.5948588e-05; calls of 7,
    # 10, 12, 20 and 24 copies of one member were lane-free; BENCHMARKS.md, log row 76).
    out, _, members = elastic_batch
    ctrl = bj.make_controller("smc-bs", PARAMS)
    order = [3, 0, 1, 2, 4, 5, 1, 3]
    queue = order + [1, 5, 0, 2, 1, 4, 0, 3]
    queued, _ = _lanes([members[i][0] for i in queue], ctrl, [members[i][1] for i in queue],
                       [members[i][2] for i in queue], lanes=8)
    wide, _ = _lanes([members[i][0] for i in queue], ctrl, [members[i][1] for i in queue],
                     [members[i][2] for i in queue], lanes=16)
    for k in ("iae", "isv", "failure", "t_end"):
        b, q, w = (np.asarray(getattr(r, k)) for r in (out, queued, wide))
        a = w[:len(order)]
        np.testing.assert_array_equal(w, q, err_msg=k)
        np.testing.assert_array_equal(a[0], a[7], err_msg=k)
        np.testing.assert_array_equal(a[2], a[6], err_msg=k)
        np.testing.assert_array_equal(a[0], b[3], err_msg=k)
        np.testing.assert_array_equal(a[2], b[1], err_msg=k)
        np.testing.assert_array_equal(w[8:], w[[order.index(i) for i in queue[8:]]], err_msg=k)


def test_a_member_out_of_steps_is_flagged_alone():
    # at the fallback's tolerances the stiff member takes about 2,900 steps, the easy one
    # about 1,900: with a budget between the two only the stiff one is flagged as the
    # solver's failure, and the easy one's numbers do not change
    ctrl = bj.make_controller("smc-bs", PARAMS)
    g0 = ctrl.default_gains(10.0, T1.start)
    stiff = eqx.tree_at(lambda g: (g.gamma, g.eps), g0, (g0.gamma * 0 + 200.0, g0.eps * 0 + 0.05))
    plants = [bj.ElasticPlant(P06, 0.0)] * 2
    # (the budgets as arrays: one program for both)
    full, _ = _lanes(plants, ctrl, [g0, stiff], [T1, T1], max_steps=np.asarray(20000, np.int32))
    short, _ = _lanes(plants, ctrl, [g0, stiff], [T1, T1], max_steps=np.asarray(2400, np.int32))
    assert full.failure.tolist() == [0, 0]
    assert short.failure[0] == 0 and short.failure[1] & FLAG_SOLVER
    np.testing.assert_array_equal(short.iae[0], full.iae[0])
    assert short.t_end[1] < full.t_end[1]


def test_a_method_without_an_embedded_pair_is_refused():
    ctrl = bj.make_controller("ctc", PARAMS)
    g = ctrl.default_gains(10.0, T1.start)
    with pytest.raises(ConfigError, match="rk4"):
        _lanes([bj.RigidPlant(PARAMS, 0.0)], ctrl, [g], [T1], method="rk4")


@pytest.mark.parametrize("fallback", [bj.SolverConfig(dt=1e-3), bj.SolverConfig(solver="dopri8"),
                                      "tsit5"])
def test_an_engine_fallback_that_is_not_adaptive_is_refused(fallback):
    with pytest.raises(ConfigError, match="fallback"):
        Engine(fallback=fallback)


def test_a_sweep_run_past_two_limits_in_its_last_step_reports_the_first():
    # sample 1429 of `biglide sweep`'s defaults around these parameters, on T4, with the
    # fallback at rtol 1e-8: its last step ends past the low singularity and the stroke;
    # the converged solve (rtol 1e-10) crosses the low singularity at 1.20921143 s, and
    # the stroke after it
    from biglide_jax.studies._sweep import SweepTask, load_config, sweep_chunk

    engine = Engine(fallback=bj.SolverConfig(rtol=1e-8, atol=1e-11))
    task = SweepTask(controller="smc-bs", gains={}, seed=0, cfg=load_config(), params=P06,
                     sign="tanh", engine=engine)
    frame = sweep_chunk(task, 1429, 1430)
    t4 = list(frame["trajectory"]).index("T4")
    assert frame["engine"][t4] == "adaptive"
    assert frame["failure"][t4] == "low_singularity"
    assert abs(frame["t_end"][t4] - 1.20921143) < 1e-5


def test_members_past_the_count_are_not_run(elastic_batch):
    # a call's padding (copies of its first member) is never taken from the queue
    out, _, members = elastic_batch
    ctrl = bj.make_controller("smc-bs", PARAMS)
    part, _ = _lanes([m[0] for m in members], ctrl, [m[1] for m in members],
                     [m[2] for m in members], count=3, lanes=2)
    for k in ("iae", "isv", "failure", "t_end"):
        np.testing.assert_array_equal(np.asarray(getattr(part, k))[:3], np.asarray(getattr(out, k))[:3])
        assert not np.asarray(getattr(part, k))[3:].any()
