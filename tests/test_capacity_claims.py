"""The payload-capacity search against a brute-force scan, and the report's claims evaluator.

* ``payload_capacity`` trisects ``[0, dm_max]``: after ``iters`` rounds every point it
  has tried lies on the lattice ``k dm_max / 3^iters``, so its answer is exactly the
  largest lattice payload below the first unstable one. The scan runs every lattice
  point for each trajectory in one batch and finds that payload directly (and checks
  that stability is monotone in the payload there, which the search assumes).
* ``_claims`` (the report's "paper's claims" table) on a small constructed study: rows
  and responses written by hand so that each claim's verdict is known, one plant made to
  agree with every claim and the other to disagree with every one.
"""

from __future__ import annotations

import numpy as np
import pytest

import biglide_jax as bj
import biglide_jax.studies._reproduce as rp
from biglide_jax.sim._batch import run_batch
from biglide_jax.studies._capacity import payload_capacities, payload_capacity

PARAMS = bj.paper_params()
DM_MAX = 0.816
ITERS = 3
# ctc on the rigid plant: stable at every payload on T2 (the answer is dm_max), up to an
# interior payload on T4. (Not T1: on the lattice of 0.816/27 kg, ctc falls at 0.39 kg
# and holds again at 0.42 kg, pid-joint falls at 0.30 kg and holds at 0.36 kg; there the
# search's assumption that stability is monotone in the payload fails.)
TRAJS = ("T2", "T4")


@pytest.mark.parametrize("kind,name", [("rigid", "ctc")])
def test_capacity_equals_brute_force_scan(kind, name):
    ctrl = bj.make_controller(name, PARAMS)
    gains = {t: ctrl.default_gains(10.0, bj.paper_trajectory(t).start) for t in TRAJS}
    counter = [0]
    cap = payload_capacity(PARAMS, kind, name, dm_max=DM_MAX, iters=ITERS, gains=gains,
                           counter=counter)
    assert counter[0] == 2 * len(TRAJS) * (ITERS + 1)
    lattice = DM_MAX * np.arange(3**ITERS + 1) / 3**ITERS
    members = [(t, dm) for t in TRAJS for dm in lattice]
    out = run_batch([bj.make_plant(PARAMS, kind, dm) for _, dm in members], ctrl,
                    [gains[t] for t, _ in members], [bj.paper_trajectory(t) for t, _ in members])
    stable = (out["failure"] == 0).reshape(len(TRAJS), lattice.size)
    interior = ends = 0
    for i, t in enumerate(TRAJS):
        row = stable[i]
        first_bad = int(np.argmin(row)) if not row.all() else row.size
        assert not row[first_bad:].any(), f"{t}: stability not monotone in the payload: {row}"
        want = -1.0 if first_bad == 0 else lattice[first_bad - 1]
        assert cap[t] == pytest.approx(want, abs=1e-12), (t, cap[t], want, row)
        interior += 0 < first_bad < row.size
        ends += first_bad == row.size
    assert interior >= 1 and ends >= 1, "both outcomes of the search must be met"


def test_searches_run_together_equal_each_run_alone():
    """Several searches in one batch per round (as the tuner's report runs its four) find
    what each finds alone, bit for bit, and count the same rollouts."""
    ctrl = bj.make_controller("ctc", PARAMS)
    base = {t: ctrl.default_gains(10.0, bj.paper_trajectory(t).start) for t in TRAJS}
    slow = {t: ctrl.default_gains(6.0, bj.paper_trajectory(t).start) for t in TRAJS}
    searches = [(base, DM_MAX), (slow, DM_MAX), (base, 3 * DM_MAX)]
    together = [0]
    found = payload_capacities(PARAMS, "rigid", "ctc", searches, iters=2, counter=together)
    alone = [0]
    each = [payload_capacity(PARAMS, "rigid", "ctc", gains=g, dm_max=d, iters=2, counter=alone)
            for g, d in searches]
    assert found == each
    assert together[0] == alone[0] == 3 * 2 * len(TRAJS) * 3
    assert len({tuple(c.values()) for c in found}) > 1, "the searches must differ to test anything"


# --------------------------------------------------------------------------------------
# the claims evaluator on a constructed study
# --------------------------------------------------------------------------------------
CONTROLLERS = list(bj.PAPER_CONTROLLERS)
TRAJ_NAMES = list(bj.PAPER_TRAJECTORIES)


def _rows(iae, stable):
    """Rows like ``criteria_rows``'s: ``iae[c][dm]`` per trajectory (split x/y), stable
    counts ``stable[c]`` at dm = 0.816 (the first trajectories stable)."""
    rows = []
    for c in CONTROLLERS:
        for dm in (0.0, 0.816):
            for k, t in enumerate(TRAJ_NAMES):
                ok = dm == 0.0 or k < stable[c]
                v = iae[c][dm] / 8 if ok else float("inf")
                rows.append(dict(controller=c, trajectory=t, dm=dm, iae_x=v, iae_y=v,
                                 isv_1=1.0 if ok else float("inf"), isv_2=1.0 if ok else float("inf"),
                                 stable=ok, failure="" if ok else "low_singularity"))
    return rows


def _series(overshoot):
    """Responses at dm = 0: a move along +x that passes its end point by ``overshoot[c]`` m."""
    ts = np.linspace(0.0, 2.0, 21)
    P_ref = np.stack([np.minimum(ts, 1.0) * 0.08 - 0.04, np.full_like(ts, 0.03)], 1)
    out = {}
    for c in CONTROLLERS:
        for t in TRAJ_NAMES:
            P = P_ref.copy()
            P[12, 0] += overshoot[c]
            out[(c, t, 0.0)] = dict(ts=ts, P=P, P_ref=P_ref, force=np.zeros_like(P), failure="")
    return out


def test_claims_on_a_constructed_study():
    # elastic: every claim holds
    iae_e = {"pid-joint": {0.0: 4.0, 0.816: 9.0}, "pid-op": {0.0: 4.0, 0.816: 8.0},
             "ctc": {0.0: 1.0, 0.816: 3.0}, "smc": {0.0: 1.0, 0.816: 2.5},
             "smc-bs": {0.0: 1.0, 0.816: 1.5}}
    stable_e = {"pid-joint": 0, "pid-op": 2, "ctc": 4, "smc": 4, "smc-bs": 4}
    over_e = {"pid-joint": 3e-3, "pid-op": 2e-3, "ctc": 5e-4, "smc": 8e-4, "smc-bs": 1e-4}
    # rigid: every claim fails (ctc tracks best and is the least sensitive, PID holds the
    # payload on all four, its overshoot is under twice the others')
    iae_r = {"pid-joint": {0.0: 4.0, 0.816: 9.0}, "pid-op": {0.0: 4.0, 0.816: 8.0},
             "ctc": {0.0: 1.0, 0.816: 1.2}, "smc": {0.0: 1.0, 0.816: 2.5},
             "smc-bs": {0.0: 1.0, 0.816: 1.5}}
    stable_r = {"pid-joint": 1, "pid-op": 4, "ctc": 4, "smc": 4, "smc-bs": 4}
    over_r = {"pid-joint": 1.5e-3, "pid-op": 1e-3, "ctc": 1e-3, "smc": 2e-4, "smc-bs": 1e-4}
    cap = {"elastic": {c: 0.1 for c in CONTROLLERS}, "rigid": {c: 0.5 for c in CONTROLLERS}}
    claims = rp._claims(_rows(iae_e, stable_e), _rows(iae_r, stable_r), _series(over_e),
                        _series(over_r), cap)
    verdicts = {name: verdict for name, verdict, _ in claims}
    expected = {}
    for plant, v in (("elastic", "agrees"), ("rigid", "disagrees")):
        for claim in ("SMC-BS gives the best tracking under the payload", "PID overshoots at dm = 0",
                      "PID is unstable with the payload",
                      "CTC and SMC are more sensitive to the payload than SMC-BS"):
            expected[f"{claim} ({plant} plant)"] = v
    assert verdicts == expected
    evidence = {name: text for name, _, text in claims}
    e = evidence["SMC-BS gives the best tracking under the payload (elastic plant)"]
    assert "smc-bs 1.5 (4/4 stable)" in e and "pid-joint fail (0/4 stable)" in e
    assert "best stable on all four: smc-bs" in e
    assert "best stable on all four: ctc" in evidence[
        "SMC-BS gives the best tracking under the payload (rigid plant)"]
    assert "pid-joint 3 mm" in evidence["PID overshoots at dm = 0 (elastic plant)"]
    assert "pid-joint 0/4, pid-op 2/4" in evidence["PID is unstable with the payload (elastic plant)"]
    s = evidence["CTC and SMC are more sensitive to the payload than SMC-BS (rigid plant)"]
    assert "ctc 0.2 m s" in s and "smc-bs 0.5 m s" in s
