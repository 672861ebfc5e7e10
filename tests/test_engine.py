"""The fast engine's accuracy contract, checked per member against a converged reference.

Each batch mixes members the fixed steps handle with members they do not: a stiff
boundary layer (smc-bs with gamma = 200 m/s^2, eps = 0.05 m/s: a slope of 4,000 1/s, past
explicit Runge-Kutta's stability limit at 2 ms), the exact sign, gains at the pole bound
and members that fail. Every member's criteria, failure bits and failure time must match
the adaptive reference at rtol 1e-10 (criteria to 1e-3 plus the contract's floors, times
to 1e-5 s), whichever path the engine took for it; and the stiff member must not have
been reported from the base step (a fast engine that never falls back would pass the
easy members only).
"""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np
import pytest

import biglide_jax as bj
from biglide_jax.sim._engine import (
    AccuracyContract, Engine, as_doubling_ratio, base_contract, engine_labels, near_steps,
    run_members, step_doubling_check,
)

PARAMS = bj.paper_params()
# at joint damping ratio 0.6 smc-bs tracks T1-T4 on the elastic plant (at the default 0.3
# it is linearly unstable there and every run fails)
P06 = PARAMS.replace(zeta_t=0.6, b_t=bj.calibrate_damping(PARAMS, 0.6))
TIGHT = bj.SolverConfig(rtol=1e-10, atol=1e-13, max_steps=400000)
CONTRACT = AccuracyContract()
T1 = bj.paper_trajectory("T1")
T3 = bj.paper_trajectory("T3")


def _assert_meets_contract(out, ref, label):
    assert np.array_equal(out["failure"], ref["failure"]), (label, out["failure"], ref["failure"])
    np.testing.assert_allclose(out["t_end"], ref["t_end"], rtol=0, atol=1e-5, err_msg=label)
    got = np.concatenate([out["iae"], out["isv"]], axis=1)
    want = np.concatenate([ref["iae"], ref["isv"]], axis=1)
    tol = CONTRACT.rtol * np.abs(want) + CONTRACT.floors()
    bad = np.abs(got - want) > tol
    assert not bad.any(), (label, np.argwhere(bad), got[bad], want[bad])


def _run_both(plants, ctrl, gains, trajs, start="equilibrium"):
    args = (bj.stack(plants), ctrl, bj.stack(gains), bj.stack(trajs))
    out = run_members(*args, start=start)
    ref = bj.run_stacked(*args, start=start, solver=TIGHT)
    return out, ref


def _fixed_runs(args, dts):
    """The criteria of stacked members at each fixed step of ``dts`` (as the checks read them)."""
    runs = (jax.tree.map(np.asarray, eqx.filter_jit(bj.batched_rollout)(
        *args, in_axes=0, solver=bj.SolverConfig(dt=dt))) for dt in dts)
    return [{k: getattr(r, k) for k in ("iae", "isv", "failure", "t_end")} for r in runs]


@pytest.fixture(scope="module")
def smc_bs_elastic():
    ctrl = bj.make_controller("smc-bs", PARAMS)
    g0 = ctrl.default_gains(10.0, T1.start)
    stiff = eqx.tree_at(lambda g: (g.gamma, g.eps), g0, (g0.gamma * 0 + 200.0, g0.eps * 0 + 0.05))
    bound = ctrl.default_gains(float(ctrl.model.omega_r) / 2, T3.start)
    members = [
        (bj.ElasticPlant(P06, 0.0), g0, T1, "easy"),
        (bj.ElasticPlant(P06, 0.0), stiff, T1, "stiff"),
        (bj.ElasticPlant(P06, 0.0), bound, T3, "pole bound"),
        (bj.ElasticPlant(P06, 0.816), g0, T1, "payload"),
        (bj.ElasticPlant(PARAMS, 0.0), g0, T1, "fails (zeta 0.3)"),
    ]
    out, ref = _run_both([m[0] for m in members], ctrl, [m[1] for m in members],
                         [m[2] for m in members])
    return members, out, ref


def test_mixed_batch_meets_the_contract_on_the_elastic_plant(smc_bs_elastic):
    members, out, ref = smc_bs_elastic
    _assert_meets_contract(out, ref, [m[3] for m in members])
    assert out["failure"][:4].tolist() == [0, 0, 0, 0] and out["failure"][4] != 0
    assert out["engine"][0] == 0  # the easy member is verified at the base step
    # the stiff one is not: past the stability limit of its boundary layer its criteria move
    # with the step (IAE_y by 6 % from 2 to 3 ms, by 81 % to 4 ms)
    assert out["engine"][1] != 0
    stiff = (bj.stack([members[1][0]]), bj.make_controller("smc-bs", PARAMS),
             bj.stack([members[1][1]]), bj.stack([T1]))
    ok, ratio = step_doubling_check(*_fixed_runs(stiff, (2e-3, 3e-3)), base_contract(CONTRACT))
    assert not ok[0] and ratio[0] > 2.0
    assert np.all(np.isnan(out["error"][out["engine"] < 0]))
    assert np.all(out["error"][out["engine"] == 0] <= 1.0)


def test_a_row_the_step_doubling_misses_is_verified_at_the_base_step():
    # a gain row of the benchmark's eval (row 5 of benchmarks/problem.py's gain_batch: K
    # and beta of the defaults scaled by these factors) whose IAE_y, 1e-6 m s, moves by
    # about a quarter of its floor from 2 to 4 ms, 4 ms being far from the asymptotic
    # range: step doubling (2 against 4 ms, margin 4) misses it by less than 2, the base
    # step's check (2 against 3 ms, margin 10) accepts it, within the contract
    ctrl = bj.make_controller("smc-bs", PARAMS)
    g0 = ctrl.default_gains(10.0, T1.start)
    g = eqx.tree_at(lambda g: (g.k, g.beta), g0,
                    (g0.k * np.array([0.9811327868458185, 0.9849713310599826]),
                     g0.beta * np.array([1.0068249765877453, 1.00588758046297])))
    args = (bj.stack([bj.ElasticPlant(P06, 0.0)]), ctrl, bj.stack([g]), bj.stack([T1]))
    fine, near, coarse = _fixed_runs(args, (2e-3, 3e-3, 4e-3))
    ok, ratio = step_doubling_check(fine, coarse, CONTRACT)
    assert not ok[0] and 1.0 < ratio[0] <= 2.0
    assert step_doubling_check(fine, near, base_contract(CONTRACT))[0][0]
    out, ref = _run_both([bj.ElasticPlant(P06, 0.0)], ctrl, [g], [T1])
    assert out["engine"][0] == 0 and out["error"][0] <= 1.0
    _assert_meets_contract(out, ref, ["near miss"])
    np.testing.assert_allclose(out["iae"][0], fine["iae"][0], rtol=1e-9)  # the 2 ms run


FLOAT32 = Engine(dtype="float32")


@pytest.fixture(scope="module")
def float32_both_plants(smc_bs_elastic):
    """The elastic batch again in single precision, and a rigid one: a computed-torque run
    whose IAE is at solver-noise level (unloaded) and a loaded one that fails."""
    members, _, ref = smc_bs_elastic
    ctrl = bj.make_controller("smc-bs", PARAMS)
    args = (bj.stack([m[0] for m in members]), ctrl, bj.stack([m[1] for m in members]),
            bj.stack([m[2] for m in members]))
    elastic = run_members(*args, engine=FLOAT32)
    ctc = bj.make_controller("ctc", PARAMS)
    g = ctc.default_gains(10.0, T1.start)
    rigid_members = [bj.RigidPlant(PARAMS, 0.0), bj.RigidPlant(PARAMS, 0.816)]
    rargs = (bj.stack(rigid_members), ctc, bj.stack([g, g]), bj.stack([T1, T1]))
    rigid = run_members(*rargs, engine=FLOAT32)
    rigid_ref = bj.run_stacked(*rargs, solver=TIGHT)
    return members, elastic, ref, rigid, rigid_ref


def test_float32_batch_meets_the_contract_on_both_plants(float32_both_plants):
    # Single precision reports only what it verified against the float64 run at 2h
    # (sim/_engine.py, 4.): every member within the contract of the rtol 1e-10 reference,
    # the easy ones from the float32 run itself, the stiff one not.
    members, elastic, ref, rigid, rigid_ref = float32_both_plants
    _assert_meets_contract(elastic, ref, [m[3] for m in members])
    _assert_meets_contract(rigid, rigid_ref, "rigid ctc, float32")
    assert elastic["engine"][0] == 0  # easy: at the base step (float32, or float64 after it)
    assert not elastic["float32"][1] and elastic["engine"][1] != 0  # stiff
    assert not elastic["float32"][4] and elastic["engine"][4] == -1  # fails: adaptive
    # the loaded one reaches the high singularity margin at 0.92 s, its float32 failure time
    # 1.3e-4 s from the float64 one at 2h: not reported from float32
    assert rigid["float32"].tolist() == [True, False] and rigid_ref["failure"][1] != 0
    assert engine_labels(FLOAT32, rigid["engine"], rigid["float32"]) == ["fixed 2 ms float32",
                                                                         "adaptive"]


def test_float32_runs_differ_from_float64_ones(float32_both_plants):
    # the single-precision path is really taken (a check that cannot fail otherwise): the
    # rigid unloaded run's float32 IAE is not the float64 one
    _, _, _, rigid, _ = float32_both_plants
    ctc = bj.make_controller("ctc", PARAMS)
    g = ctc.default_gains(10.0, T1.start)
    double = run_members(bj.stack([bj.RigidPlant(PARAMS, 0.0)]), ctc, bj.stack([g]),
                         bj.stack([T1]))
    assert double["engine"][0] == 0 and not double["float32"].any()
    assert rigid["float32"][0] and rigid["iae"][0, 0] != double["iae"][0, 0]


def test_a_float32_member_does_not_depend_on_its_batch(float32_both_plants):
    members, elastic, _, _, _ = float32_both_plants
    ctrl = bj.make_controller("smc-bs", PARAMS)
    order = [3, 0, 0, 2, 1]
    other = run_members(bj.stack([members[i][0] for i in order]), ctrl,
                        bj.stack([members[i][1] for i in order]),
                        bj.stack([members[i][2] for i in order]), engine=FLOAT32)
    for j, i in enumerate(order):
        for k in ("iae", "isv", "failure", "t_end", "engine", "float32"):
            np.testing.assert_array_equal(other[k][j], elastic[k][i], err_msg=f"member {i}, {k}")


# A sweep run (biglide sweep's default sampling around P06, sample 233, T1) that the
# check without its margin accepted at 2 ms although 2 and 4 ms were both 0.55 % off in
# IAE_x (BENCHMARKS.md, log row 69): a payload of 0.52 kg, linearly unstable at the start.
SENSITIVE = dict(m=0.03134128482446093, m1=0.8022945459869272, m2=0.8464315139967948,
                 ms1=0.004201649964021089, ms2=0.004235465443577546, J1=0.0002116837265910183,
                 J2=0.00023948062476272374, m_a=0.36150237303783883, k_t=208.53040984721153,
                 Gfs=0.28295700447678457, Gfc=0.18863800298452305, b=0.2344854177743091,
                 b_t=7.789587298445797)
SENSITIVE_DM = 0.5151219156681213  # (so sensitive that 6 digits of these lose the effect)


def test_a_sensitive_run_is_not_accepted_on_two_steps_that_agree_and_are_wrong():
    ctrl = bj.make_controller("smc-bs", P06)
    g = ctrl.default_gains(10.0, T1.start)
    args = (bj.stack([bj.ElasticPlant(P06.replace(**SENSITIVE), SENSITIVE_DM)]), ctrl, bj.stack([g]),
            bj.stack([T1]))
    ref = bj.run_stacked(*args, solver=TIGHT)
    out = run_members(*args)
    _assert_meets_contract(out, ref, "sensitive run")
    assert out["engine"][0] != 0
    # without the margin the first check accepts its 2 ms run, outside the contract
    fine, coarse = _fixed_runs(args, (2e-3, 4e-3))
    assert step_doubling_check(fine, coarse, AccuracyContract(margin=1.0))[0][0]
    with pytest.raises(AssertionError):
        _assert_meets_contract(fine, ref, "2 ms run")
    # and the base step's check, against 3 ms, refuses it even without its margin
    plain = run_members(*args, engine=Engine(contract=AccuracyContract(margin=1.0, near_margin=1.0)))
    assert plain["engine"][0] != 0
    _assert_meets_contract(plain, ref, "sensitive run, no margin")


# A sweep run (biglide sweep's default sampling around P06, sample 3,506, T3) whose 2 and
# 4 ms runs agree within a tenth of step doubling's bound while the 2 ms IAE_x is 1.22
# times its tolerance off; its 3 ms run does not agree (BENCHMARKS.md, log row 86).
AGREE_BY_CHANCE = dict(m=0.033417762161797246, m1=0.8694224334523458, m2=0.7817002217688824,
                       ms1=0.00450245756475702, ms2=0.004386241619607669,
                       J1=0.00024192807217884575, J2=0.00025676680777453765,
                       m_a=0.37295231359146835, k_t=216.82230554212367, Gfs=0.32115214472761544,
                       Gfc=0.2141014298184103, b=0.21966159819691566, b_t=8.021353977986317)
AGREE_BY_CHANCE_DM = 0.5415221168628299


def test_a_run_whose_2_and_4_ms_runs_agree_outside_the_contract_is_refused_at_the_base_step():
    ctrl = bj.make_controller("smc-bs", P06)
    g = ctrl.default_gains(10.0, T3.start)
    args = (bj.stack([bj.ElasticPlant(P06.replace(**AGREE_BY_CHANCE), AGREE_BY_CHANCE_DM)]), ctrl,
            bj.stack([g]), bj.stack([T3]))
    ref = bj.run_stacked(*args, solver=TIGHT)
    fine, near, coarse = _fixed_runs(args, (2e-3, 3e-3, 4e-3))
    # the case: step doubling accepts the 2 ms run, which is outside the contract
    assert step_doubling_check(fine, coarse, CONTRACT)[0][0]
    with pytest.raises(AssertionError):
        _assert_meets_contract(fine, ref, "2 ms run")
    # and the check against 3 ms refuses it, even at step doubling's margin
    assert not step_doubling_check(fine, near, base_contract(CONTRACT))[0][0]
    assert not step_doubling_check(fine, near, CONTRACT)[0][0]
    out = run_members(*args)
    assert out["engine"][0] > 0  # refined
    _assert_meets_contract(out, ref, "agreeing by chance")


def test_exact_sign_runs_on_the_adaptive_path():
    # A discontinuous law is not verifiable by the fixed steps' check (module doc of sim/_engine.py):
    # its members go to the adaptive path, bit for bit what run_stacked gives. (There the
    # step size collapses at the switching surface and the run is flagged "solver", as
    # is the adaptive reference at rtol 1e-10: no number is reported as converged.)
    ctrl = bj.make_controller("smc-bs", PARAMS, "exact")
    assert ctrl.discontinuous and not bj.make_controller("smc-bs", PARAMS, "sat").discontinuous
    g0 = ctrl.default_gains(10.0, T1.start)
    args = (bj.stack([bj.RigidPlant(PARAMS, 0.0)]), ctrl, bj.stack([g0]), bj.stack([T1]))
    out, ref = run_members(*args), bj.run_stacked(*args)
    assert out["engine"].tolist() == [-1]
    for k in ("iae", "isv", "failure", "t_end"):
        np.testing.assert_array_equal(out[k], ref[k])


@pytest.mark.slow  # the location itself is in the default run: tests/test_failure_time.py
def test_failure_time_located_through_the_engine():
    # the case of tests/test_failure_time.py: the crossing at 0.34348 s (SciPy, MuJoCo)
    p06 = PARAMS.replace(zeta_t=0.6, b_t=bj.calibrate_damping(PARAMS, 0.6))
    move = bj.Quintic((-0.03, 0.035), (0.02, 0.05), 1.0, 2.0)
    ctrl = bj.make_controller("ctc", PARAMS)
    g = ctrl.default_gains(10.0, move.start)
    out, ref = _run_both([bj.ElasticPlant(p06, 0.2), bj.ElasticPlant(p06, 0.0)], ctrl, [g, g],
                         [move, move], start="rest")
    _assert_meets_contract(out, ref, "ctc failure")
    assert out["failure"][0] == 1 and out["failure"][1] == 0
    assert abs(out["t_end"][0] - 0.34348) < 1e-5


def test_a_member_does_not_depend_on_its_batch(smc_bs_elastic):
    members, out, _ = smc_bs_elastic
    ctrl = bj.make_controller("smc-bs", PARAMS)
    for i in (0, 1):
        alone = run_members(bj.stack([members[i][0]]), ctrl, bj.stack([members[i][1]]),
                            bj.stack([members[i][2]]))
        for k in ("iae", "isv", "failure", "t_end", "engine"):
            np.testing.assert_array_equal(alone[k][0], out[k][i], err_msg=f"member {i}, {k}")
    # another batch: the members reversed, one twice, the padding different
    order = [4, 3, 2, 1, 0, 1]
    other = run_members(bj.stack([members[i][0] for i in order]), ctrl,
                        bj.stack([members[i][1] for i in order]),
                        bj.stack([members[i][2] for i in order]))
    for j, i in enumerate(order):
        for k in ("iae", "isv", "failure", "t_end", "engine"):
            np.testing.assert_array_equal(other[k][j], out[k][i], err_msg=f"member {i}, {k}")


def test_a_block_of_on_devices_runs_on_its_devices_with_the_same_numbers(smc_bs_elastic):
    # sim/_batch.py, on_devices: biglide tune's comparison runs on the devices its
    # gradient steps leave idle; a member's numbers do not depend on the devices
    members, out, _ = smc_bs_elastic
    ctrl = bj.make_controller("smc-bs", PARAMS)
    args = (bj.stack([m[0] for m in members]), ctrl, bj.stack([m[1] for m in members]),
            bj.stack([m[2] for m in members]))
    last = jax.local_devices()[-1]
    with bj.on_devices([last]):
        assert bj.batch_devices() == [last]
        assert jax.numpy.zeros(1).devices() == {last}
        on_last = run_members(*args, engine=Engine())
    assert bj.batch_devices() == list(jax.local_devices())
    for k in ("iae", "isv", "failure", "t_end", "engine", "error"):
        np.testing.assert_array_equal(on_last[k], out[k], err_msg=k)
    with pytest.raises(bj.ConfigError, match="at least one device"):
        with bj.on_devices([]):
            pass


def test_a_member_does_not_depend_on_the_size_of_its_calls(smc_bs_elastic, monkeypatch):
    # A pass of few members runs in calls of 8 lanes (sim/_engine.py, _CALL_SIZES): the
    # numbers must be those of calls of the engine's full 64 lanes, bit for bit, the
    # refinements and the adaptive fallback included.
    import biglide_jax.sim._engine as engine_module
    members, out, _ = smc_bs_elastic
    ctrl = bj.make_controller("smc-bs", PARAMS)
    args = (bj.stack([m[0] for m in members]), ctrl, bj.stack([m[1] for m in members]),
            bj.stack([m[2] for m in members]))
    lanes_of_calls = lambda: {size for _, _, size, _ in engine_module._calls(len(members), 64)}
    assert lanes_of_calls() == {8}
    small = run_members(*args, engine=Engine(lanes=64))
    monkeypatch.setattr(engine_module, "_CALL_SIZES", ())
    full = run_members(*args, engine=Engine(lanes=64))
    assert lanes_of_calls() == {64}
    assert set(small["engine"].tolist()) != {0}  # refinements or fallbacks were exercised
    for k in ("iae", "isv", "failure", "t_end", "engine", "error"):
        np.testing.assert_array_equal(small[k], full[k], err_msg=k)


def test_an_adaptive_member_does_not_depend_on_its_place_in_a_call():
    # XLA's CPU code for the vmapped adaptive solve rounds the batch's last SIMD vector
    # differently (sim/_batch.py, TAIL_LANES): the same member first and last of 16, in
    # calls of 16 lanes, must give the same numbers bit for bit (before the tail lanes, the
    # last one sat in the last vector, and its IAE_x differed by 1e-10 relative).
    ctrl = bj.make_controller("smc-bs", PARAMS)
    g0 = ctrl.default_gains(10.0, T1.start)
    plants = [bj.ElasticPlant(P06, 0.1 + 0.02 * i) for i in range(16)]
    plants[-1] = plants[0]
    args = (bj.stack(plants), ctrl, bj.stack([g0] * 16), bj.stack([T1] * 16))
    out = bj.run_stacked(*args, lanes=16)
    assert out["failure"][0] == 0
    for k in ("iae", "isv", "failure", "t_end"):
        np.testing.assert_array_equal(out[k][-1], out[k][0], err_msg=k)


def test_adaptive_engine_is_the_adaptive_path():
    ctrl = bj.make_controller("ctc", PARAMS)
    g = ctrl.default_gains(10.0, T1.start)
    args = (bj.stack([bj.RigidPlant(PARAMS, 0.3)]), ctrl, bj.stack([g]), bj.stack([T1]))
    out = run_members(*args, engine="adaptive")
    ref = bj.run_stacked(*args)
    for k in ("iae", "isv", "failure", "t_end"):
        np.testing.assert_array_equal(out[k], ref[k])
    assert out["engine"][0] == -1


def test_check_accepts_within_the_contract_only():
    base = dict(iae=np.array([[1e-3, 2e-3]] * 4), isv=np.array([[10.0, 20.0]] * 4),
                failure=np.zeros(4, np.int32), t_end=np.full(4, 2.0))
    other = {k: v.copy() for k, v in base.items()}
    other["iae"][1, 0] *= 1 + 5e-4  # within rtol, not within rtol / margin
    other["isv"][2, 1] *= 1 + 2e-4  # within rtol / margin
    other["failure"][3] = 1  # a failure on one side only
    ok, ratio = step_doubling_check(base, other, CONTRACT)
    assert CONTRACT.margin == 4.0
    assert ok.tolist() == [True, False, True, False]
    assert ratio[0] == 0.0
    assert ratio[1] == pytest.approx(4 * 5e-7 / (1e-3 * 1e-3 + CONTRACT.iae_floor))
    # without the margin the second one passes
    plain = step_doubling_check(base, other, AccuracyContract(margin=1.0))[0]
    assert plain.tolist() == [True, True, True, False]
    with pytest.raises(bj.ConfigError):
        AccuracyContract(margin=0.5)
    nan = {k: v.copy() for k, v in base.items()}
    nan["isv"][0, 0] = np.nan
    assert not step_doubling_check(nan, base, CONTRACT)[0][0]


def test_a_contract_without_failed_criteria_judges_failed_members_by_their_time():
    # Two members failed at both steps: criteria 10 % apart, failure times 0.05 s apart.
    fine = dict(iae=np.array([[1e-3, 2e-3]] * 2), isv=np.array([[10.0, 20.0]] * 2),
                failure=np.array([4, 4], np.int32), t_end=np.array([0.60, 0.60]))
    coarse = dict(iae=fine["iae"] * 1.1, isv=fine["isv"] * 1.1, failure=np.array([4, 2], np.int32),
                  t_end=np.array([0.65, 0.65]))
    strict = step_doubling_check(fine, coarse, CONTRACT)[0]
    loose = AccuracyContract(t_tol=0.1, failed_criteria=False)
    ok, ratio = step_doubling_check(fine, coarse, loose)
    assert strict.tolist() == [False, False]
    assert ok.tolist() == [True, False]  # the second changed its failure bits
    assert ratio[0] == pytest.approx(0.5)
    # a member stable at both steps is still held to its criteria
    stable = {k: v.copy() for k, v in fine.items()}
    stable["failure"][:] = 0
    stable_c = {k: v.copy() for k, v in coarse.items()}
    stable_c["failure"][:] = 0
    stable_c["t_end"][:] = stable["t_end"]
    assert step_doubling_check(stable, stable_c, loose)[0].tolist() == [False, False]
    with pytest.raises(bj.ConfigError):
        AccuracyContract(failed_criteria="no")


@pytest.mark.parametrize("count", [1, 8, 10, 17, 72, 210, 256, 300, 490, 700, 3360, 8192, 8200])
def test_the_calls_of_a_pass_hold_every_member_once_and_waste_little(count):
    import biglide_jax.sim._engine as engine_module
    calls = engine_module._calls(count, 256)
    assert [c[0] for c in calls] == [0] + [c[1] for c in calls[:-1]] and calls[-1][1] == count
    assert all(0 < b - a <= size <= 256 for a, b, size, _ in calls)
    per_device = {}
    for _, _, size, dev in calls:
        per_device[dev] = per_device.get(dev, 0) + size
    n_dev = len(jax.local_devices())
    # the busiest device carries at most what one call of 256 per device would, rounded
    assert max(per_device.values()) <= max(256, -(-count // (256 * n_dev)) * 256)
    # the padding: under one call of 256 per device, and no call of 256 half empty
    assert sum(per_device.values()) - count < 256 * n_dev
    assert all(b - a > 128 or size < 256 for a, b, size, _ in calls)


@pytest.mark.parametrize("count", [1, 8, 9, 17, 100, 513, 1735, 5000])
def test_the_fallback_deals_its_members_over_calls_that_keep_their_order(count):
    # Each member once; each call's queue in the order given (the longest first), at most
    # a queue long; the members dealt in turn, so that every call (and device) gets a like
    # share of the long and the short runs (sim/_engine.py, _fallback_calls).
    import biglide_jax.sim._engine as engine_module
    calls = engine_module._fallback_calls(count)
    positions = np.concatenate([pos for pos, _, _, _ in calls])
    np.testing.assert_array_equal(np.sort(positions), np.arange(count))
    assert all(np.all(np.diff(pos) > 0) and pos.size <= size for pos, size, _, _ in calls)
    n = len(calls)
    assert all(np.array_equal(pos, np.arange(i, count, n)) for i, (pos, _, _, _) in enumerate(calls))
    devices = jax.local_devices()
    assert [dev for _, _, _, dev in calls] == [devices[i % len(devices)] for i in range(n)]


def test_a_small_pass_is_not_split_into_calls_that_cost_more():
    # A call of 8 lanes costs about what one of 40 does (sim/_engine.py, _CALL_FLOOR): the
    # tuner's CMA-ES generation (9 candidates x 8 scenarios, calls of 64) goes in calls of
    # 64, not in nine of 8; a pass that fits one call of 8 per device still goes in 8s.
    import biglide_jax.sim._engine as engine_module
    n_dev = len(jax.local_devices())

    def busiest(count, lanes):
        costs = {}
        for _, _, size, dev in engine_module._calls(count, lanes):
            costs[dev] = costs.get(dev, 0) + engine_module._call_cost(size)
        return max(costs.values()), min(costs.values()) if len(costs) == n_dev else 0

    assert busiest(72, 64)[0] <= -(-2 // n_dev) * 64  # no worse than two calls of 64
    assert {size for _, _, size, _ in engine_module._calls(8 * n_dev, 64)} == {8}
    assert busiest(24 * n_dev, 64)[0] <= 64  # one call of 64 per device, not three of 8
    # no device's calls cost more than one call more than another's
    high, low = busiest(500, 256)
    assert high - low <= 256


def test_a_member_far_from_the_contract_is_not_refined():
    # module doc of sim/_engine.py, 2.: with L refinements left, a ratio above 2^(5 L)
    # (Tsit5) goes to the adaptive path; one that failed at one step only is refined
    import biglide_jax.sim._engine as engine_module
    eng = Engine(refinements=2)
    ratio = np.array([1.5, 1000.0, 1100.0, 30.0, 40.0, 5e4])
    same = dict(failure=np.zeros(6, np.int32))
    cut = dict(failure=np.array([0, 0, 0, 0, 0, 2], np.int32))
    assert engine_module._hopeful(same, same, ratio, eng, 0).tolist() == [True, True, False, True, True, False]
    assert engine_module._hopeful(same, same, ratio, eng, 1).tolist() == [True, False, False, True, False, False]
    assert engine_module._hopeful(same, cut, ratio, eng, 1).tolist() == [True, False, False, True, False, True]
    assert not engine_module._hopeful(same, same, ratio, Engine(method="rk4"), 0)[1]  # 2^(4 2) < 1000


@pytest.mark.parametrize("n_fine", [2, 3, 1000, 1001])
def test_the_base_check_ratio_converts_to_step_doublings_in_the_asymptotic_range(n_fine):
    # criteria whose error is exactly K h^5 (Tsit5's order): the base check's ratio against
    # the run at near_steps(n_fine) steps, converted, is step doubling's against 2h
    horizon, p = 2.0, 5  # (p: Tsit5's order)
    exact = np.array([[2e-4, 3e-6]]), np.array([[40.0, 25.0]])
    def at(n):
        e = 1e-4 * (n_fine / n) ** p  # relative error 1e-4 at h
        return dict(iae=exact[0] * (1 + e), isv=exact[1] * (1 + e), failure=np.zeros(1, np.int32),
                    t_end=np.full(1, horizon))
    fine = at(n_fine)
    _, near_ratio = step_doubling_check(fine, at(near_steps(n_fine)), base_contract(CONTRACT))
    _, doubling_ratio = step_doubling_check(fine, at(n_fine / 2), CONTRACT)
    np.testing.assert_allclose(as_doubling_ratio(near_ratio, Engine(), n_fine), doubling_ratio,
                               rtol=1e-9)
    assert near_steps(n_fine) < n_fine


@pytest.mark.parametrize("bad", [dict(kind="fastest"), dict(dt=-1e-3), dict(dt=float("nan")),
                                 dict(refinements=-1), dict(method="euler"), dict(lanes=0),
                                 dict(lanes=100), dict(dtype="float16"),
                                 dict(dtype="float32", kind="adaptive")])
def test_bad_engine_settings_are_refused(bad):
    with pytest.raises(bj.ConfigError) as err:
        Engine(**bad)
    assert str(list(bad.values())[0])[:4] in str(err.value)
