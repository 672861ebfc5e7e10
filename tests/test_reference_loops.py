"""Whole closed loops against the independent NumPy model integrated by SciPy.

The library's ``rollout`` (diffrax, adaptive Tsit5 at rtol 1e-10) against
``benchmarks/reference_model.py`` (MODEL.md written again in NumPy, no ``biglide_jax``)
under ``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-10), over short moves (0.3 s):

* every controller on the rigid plant and on the elastic plant; across the default
  cases every option value occurs (link and motor measurement, smooth and exact
  friction, continuous control and control sampled at 250 Hz with zero-order hold,
  against the reference's own ``sampled_rollout``, and encoders quantised inside a
  sampled loop); the slow suite completes each controller's set (see ``_cases``);
* per case two members, one compilation: pole-placement gains scaled differently per
  axis (so a swapped axis shows) on one move, with the payload 0 on some cases (IAE
  compared at dm = 0 too) and 0.2 or 0.4 kg on others; and weak gains (omega = 3 rad/s,
  switching gain 2 m/s^2) with the paper's payload on another move, which fall into the
  low singularity: failure, reason and time are compared.

Both sides start from their own computation of the plant's rest state (springs carrying
the static load) with the controller state zero. Every criterion agrees within
``RTOL`` = 1e-3 relative, or ``IAE_FLOOR`` = 1e-8 m s absolute for an IAE (on the rigid
plant a model-based law tracks exactly and both sides report their own truncation error).
The failure time: both sides locate the crossing of the limit (``solve_ivp`` events; the
library by a root-find on its dense output), and agree within ``T_TOL`` = 1e-5 s; the
criteria of a failed member are compared over the library's ``[0, t_lib]`` (the
reference integrated to that time on the same sample grid).
"""

from __future__ import annotations

import equinox as eqx
import numpy as np
import pytest

import biglide_jax as bj
import reference_model as rm

PARAMS = bj.paper_params()
PD = PARAMS.as_dict()
# The elastic plant at joint damping ratio 0.6 (as in tests/test_reference_field.py and the
# benchmark): at the paper's 0.3, pid-joint started from rest rings up into the low
# singularity on these moves.
P06 = PARAMS.replace(zeta_t=0.6, b_t=bj.calibrate_damping(PARAMS, 0.6))
HORIZON = 0.3
RATE = 250.0  # Hz
QUANTUM = 2e-5  # m
SOLVER = bj.SolverConfig(rtol=1e-10, atol=1e-13, max_steps=100_000, differentiation="forward")
ROLLOUT = eqx.filter_jit(bj.rollout)
RTOL = 1e-3
IAE_FLOOR = 1e-8  # m s
T_TOL = 1e-5  # s: both sides locate the crossing (see above)
MOVES = (((-0.02, 0.045), (0.02, 0.05), 0.2), ((0.01, 0.05), (-0.01, 0.035), 0.25))
AXIS_SCALE = np.array([0.9, 1.15])  # per-axis factors on the design gains


def _cases():
    """(controller, plant, friction, measurement, sample rate, quantum, payload of member 0).

    The default run has ten (each controller on both plants; across them every option
    value, quantised encoders included); the slow suite adds the rest of each
    controller's row, so that every controller meets link and motor measurement, smooth
    and exact friction, continuous and sampled control on the elastic plant.
    The design member's payload: 0 or 0.4 kg on the rigid plant, 0.2 kg with link
    measurement, 0 with motor measurement (the springs' sag under a payload, which the
    motor encoders do not see, takes the loop into the low singularity).
    """
    slow = pytest.mark.slow
    C = lambda *c, marks=(): pytest.param(c, marks=marks, id=_case_id(c))
    return [
        C("pid-joint", "rigid", None, "link", None, 0.0, 0.0),
        C("pid-joint", "elastic", "exact", "motor", RATE, 0.0, 0.0),
        C("pid-joint", "elastic", "smooth", "link", None, 0.0, 0.2, marks=slow),
        C("pid-op", "rigid", None, "link", RATE, QUANTUM, 0.4),
        C("pid-op", "elastic", "smooth", "link", None, 0.0, 0.2),
        C("pid-op", "elastic", "exact", "motor", RATE, 0.0, 0.0, marks=slow),
        C("ctc", "rigid", None, "link", None, 0.0, 0.4),
        C("ctc", "elastic", "smooth", "motor", None, 0.0, 0.0),
        C("ctc", "elastic", "exact", "link", RATE, 0.0, 0.2, marks=slow),
        C("smc", "rigid", None, "link", RATE, 0.0, 0.0),
        C("smc", "elastic", "exact", "link", RATE, 0.0, 0.2),
        C("smc", "elastic", "smooth", "motor", None, 0.0, 0.0, marks=slow),
        C("smc-bs", "rigid", None, "link", None, 0.0, 0.4),
        C("smc-bs", "elastic", "smooth", "motor", RATE, 0.0, 0.0),
        C("smc-bs", "elastic", "exact", "link", None, 0.0, 0.2, marks=slow),
        C("pid-joint", "rigid", None, "link", RATE, QUANTUM, 0.0, marks=slow),
        C("pid-op", "elastic", "smooth", "motor", RATE, QUANTUM, 0.0, marks=slow),
        C("smc-bs", "elastic", "smooth", "motor", RATE, QUANTUM, 0.0, marks=slow),
    ]


def _case_id(case):
    name, plant, fr, ms, rate, q, _ = case
    parts = [name, plant] + ([fr, ms] if plant == "elastic" else [])
    parts += ["sampled" if rate else "continuous"] + (["quantised"] if q else [])
    return "-".join(parts)


CASES = _cases()


def _gains(ctrl, P0, weak):
    """Design gains at P0 scaled per axis, or weak ones that cannot hold the payload."""
    if weak:
        g = ctrl.default_gains(3.0, np.asarray(P0))
        for key in ("eta", "gamma"):
            if key in g.KEYS:
                g = g.replace(**{key: np.full(2, 2.0)})
        return g
    g = ctrl.default_gains(10.0, np.asarray(P0))
    return g.replace(**{k: np.asarray(getattr(g, k)) * (1.0 if k == "eps" else AXIS_SCALE)
                        for k in g.KEYS})


def _plants(kind, friction, measurement, quantum, dm):
    if kind == "rigid":
        lib, ref = bj.RigidPlant(PARAMS, dm), rm.RigidPlant(PD, dm)
    else:
        lib = bj.ElasticPlant(P06, dm, friction=friction, measurement=measurement)
        ref = rm.ElasticPlant(P06.as_dict(), dm, friction=friction, measurement=measurement)
    if quantum:
        lib, ref = bj.SensedPlant(lib, quantum=quantum), rm.QuantisedPlant(ref, quantum)
    return lib, ref


def _reference(ref_plant, ctrl_name, gains, move, rate, until=None):
    P0, P1, tm = move
    ctrl = rm.Controller(ctrl_name, PD, "tanh")
    g = {k: np.asarray(getattr(gains, k), float) for k in gains.KEYS}
    traj = rm.Quintic(P0, P1, tm)
    x0 = ref_plant.rest_state(P0)
    kw = dict(x0=x0, c0=np.zeros(ctrl.n_state), method="DOP853", rtol=1e-10, atol=1e-13)
    if rate is None:
        return rm.rollout(ref_plant, ctrl, g, traj, HORIZON if until is None else until,
                          events=until is None, **kw)
    return rm.sampled_rollout(ref_plant, ctrl, g, traj, HORIZON, rate, events=until is None,
                              until=until, **kw)


def _close(name, lib, ref, floor=0.0):
    lib, ref = np.asarray(lib, float), np.asarray(ref, float)
    for i in range(lib.size):
        assert abs(lib[i] - ref[i]) <= max(RTOL * abs(ref[i]), floor), (
            f"{name}[{i}]: library {lib[i]:.10g}, SciPy reference {ref[i]:.10g}")


@pytest.mark.parametrize("case", CASES)
def test_closed_loop_matches_scipy(case):
    name, kind, friction, measurement, rate, quantum, dm0 = case
    ctrl = bj.make_controller(name, PARAMS)
    members = [(MOVES[0], dm0, False), (MOVES[1], float(PARAMS.dm_paper), True)]
    for move, dm, weak in members:
        # one compilation per case: both members have the same structure
        lib_plant, ref_plant = _plants(kind, friction, measurement, quantum, dm)
        gains = _gains(ctrl, move[0], weak)
        out = ROLLOUT(lib_plant, ctrl, gains, bj.Quintic(*move, HORIZON), start="rest",
                      sample_rate=rate, solver=SOLVER)
        ref = _reference(ref_plant, name, gains, move, rate)
        np.testing.assert_allclose(np.asarray(out.state0), ref["x0"], rtol=0, atol=1e-12)
        assert bj.failure_reason(int(out.failure)) == ref["reason"], (weak, ref["t_end"])
        # the design gains hold the move, the weak ones fall (so the failure time is compared)
        assert ref["failed"] == weak, (weak, ref["reason"], ref["t_end"])
        t_lib = float(out.t_end)
        if ref["failed"]:
            assert abs(t_lib - ref["t_end"]) <= T_TOL, (t_lib, ref["t_end"])
            ref = _reference(ref_plant, name, gains, move, rate, until=t_lib)
        else:
            assert t_lib == pytest.approx(HORIZON, abs=1e-12)
            np.testing.assert_allclose(np.asarray(out.final_state), ref["final"], rtol=1e-4,
                                       atol=1e-8)
        _close("iae", out.iae, ref["iae"], IAE_FLOOR)
        _close("isv", out.isv, ref["isv"])
