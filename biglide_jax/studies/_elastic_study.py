"""``biglide reproduce``'s section "Beyond the paper: elastic-aware control" (issue 13).

The elastic-aware laws (``controllers.ELASTIC_CONTROLLERS``: ``composite``, ``cascade``)
through the same study as the paper's five: T1-T4 x dm in {0, 0.816} on the elastic plant
(measurement ``both``, their design case) and on the rigid one; the damping ratio x
measurement sensitivity (``link``, ``motor``, ``both``: without the motor encoders the
laws fall back to their slow part); the payload capacity; the linearised closed-loop
eigenvalues. The controllers always use the nominal model at the calibrated joint
(damping ratio 0.3): only the plant's damping moves in the sensitivity study.

The recommendation ("which controller to pick") is computed from the runs: among every
controller (the paper's on ``link``, the new ones on ``both``) stable on all eight runs on
the elastic plant, the one with the smallest summed IAE, against the paper's smc-bs on the
rigid plant at its default gains (issue 13's target).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..controllers import DEFAULT_OMEGA, ELASTIC_CONTROLLERS, FAST_DAMPING, FAST_RATIO, make_controller
from ..io._plotting import capacity_figure, criteria_bars, response_figure
from ..model._dynamics import operational_inertia

from ..sim._closedloop import SolverConfig, linearised_eigenvalues
from ..sim._workers import DeviceWorkers
from ..trajectories._trajectories import PAPER_TRAJECTORIES
from ._capacity import payload_capacity
from ._runs import N_SAVE, study, with_zeta
from ._simulate import make_plant

MEASUREMENT = "both"  # the new laws' design case
SENS_MEASUREMENTS = ("link", "motor", "both")
ZETAS = (0.1, 0.3, 0.6)


def n_rollouts(capacity_iters: int, n_traj: int = 4, n_dm: int = 2) -> int:
    per = n_traj * n_dm
    n = len(ELASTIC_CONTROLLERS)
    return n * per * (2 + len(ZETAS) * len(SENS_MEASUREMENTS) - 1) + 2 * n * 2 * n_traj * (1 + capacity_iters)


def run_study(plant_params, model, kind, names, trajs, dms, *, measurement=MEASUREMENT,
              omega=DEFAULT_OMEGA, progress=None, solver=SolverConfig(), n_save=N_SAVE,
              engine="fast"):
    """``_runs.study`` of the new laws, on the nominal ``model`` whatever the plant's."""
    return study(plant_params, kind, names, trajs, dms, measurement=measurement, omega=omega,
                 progress=progress, solver=solver, n_save=n_save, engine=engine, model=model)


def _eigen(params):
    """Largest real part of the linearised closed loop (``both``, friction off, dm = 0) and
    the slow poles (the six of smallest modulus) at T1's and T2's start."""
    rows = []
    poses = {"T1 start": PAPER_TRAJECTORIES["T1"][0], "T2 start": PAPER_TRAJECTORIES["T2"][0]}
    for zeta in ZETAS:
        plant = make_plant(with_zeta(params, zeta), "elastic", 0.0, measurement=MEASUREMENT,
                           friction="none")
        for label, P0 in poses.items():
            for c in ELASTIC_CONTROLLERS:
                ctrl = make_controller(c, params)
                ev, flag = linearised_eigenvalues(plant, ctrl, ctrl.default_gains(DEFAULT_OMEGA, P0), P0)
                ev = np.asarray(ev)
                slow = sorted(ev, key=abs)[:6]
                rows.append(dict(zeta=zeta, pose=label, controller=c, max_real=float(np.max(ev.real)),
                                 slow_abs=[float(abs(v)) for v in slow],
                                 fast_abs=[float(abs(v)) for v in sorted(ev, key=abs)[6:]],
                                 flag=int(flag)))
    return rows


def section_tasks(params, *, trajs, dms, progress=None, capacity_iters=6, engine="fast",
                  submit=None) -> dict:
    """The section's runs, each given to ``submit(controller, fn, *args, **kwargs)``, which
    returns a handle with ``result()`` (``biglide reproduce`` gives each controller's runs
    to one of its device workers, :meth:`~biglide_jax.sim._workers.DeviceWorkers.submit_for`):
    ``{"study": {kind: [handle per controller]}, "sens": [(zeta, meas, b_t, [handle per
    controller] or None: the design case's study)], "cap": {kind: {controller: handle}},
    "eig": handle}``. :func:`section_results` collects them. ``submit`` None: each runs
    in this thread when its result is first asked for."""
    submit = DeviceWorkers().submit_for if submit is None else submit
    names = list(ELASTIC_CONTROLLERS)
    tasks = dict(study={kind: [submit(c, run_study, params, params, kind, [c], trajs, dms, progress=progress)
                               for c in names] for kind in ("elastic", "rigid")})
    tasks["sens"] = []
    for zeta in ZETAS:
        pz = with_zeta(params, zeta)
        for meas in SENS_MEASUREMENTS:
            task = None if meas == MEASUREMENT and pz is params else [submit(
                c, run_study, pz, params, "elastic", [c], trajs, dms, measurement=meas,
                progress=progress, n_save=0, engine=engine) for c in names]
            tasks["sens"].append((zeta, meas, float(pz.b_t), task))
    dm_max = float(params.dm_paper)
    tasks["cap"] = {kind: {c: submit(c, payload_capacity, params, kind, c, dm_max=dm_max,
                                     iters=capacity_iters, measurement=MEASUREMENT,
                                     progress=progress, engine=engine)
                           for c in names} for kind in ("elastic", "rigid")}
    tasks["eig"] = submit(None, _eigen, params)
    return tasks


def joined_study(handles):
    """The ``(rows, series)`` of ``_runs.study`` from the handles of its controllers'
    studies, in their order."""
    rows, series = [], {}
    for h in handles:
        r, s = h.result()
        rows += r
        series.update(s)
    return rows, series


def study_figures(out, kind, series, rows, labels, shown, dms, *, stem, what=None,
                  fig_format="png") -> list[str]:
    """One plant's figures of a study, in ``out``: the responses of the controllers
    ``labels`` on each trajectory of ``shown`` at each payload of ``dms``, then the
    criteria over T1-T4 at each payload (titled by ``what``, None: the paper's
    controllers); returns their file names, ``{stem}_{kind}_...``."""
    names = []
    for t in shown:
        for dm in dms:
            name = f"{stem}_{kind}_{t}_dm{dm:g}.{fig_format}"
            response_figure({c: series[(c, t, dm)] for c in labels},
                            f"{what + ', ' if what else ''}{kind} plant, {t}, dm = {dm:g} kg", out / name)
            names.append(name)
    for dm in dms:
        name = f"{stem}_{kind}_criteria_dm{dm:g}.{fig_format}"
        criteria_bars(rows, dm, f"{what or 'criteria'} over T1-T4, {kind} plant, dm = {dm:g} kg", out / name)
        names.append(name)
    return names


def section_results(tasks, params, out, *, dms, fig_format="png") -> dict:
    """The results of :func:`section_tasks` as a dict with ``rows_e``, ``rows_r`` (the
    metric rows of the new laws), ``sens``, ``cap``, ``cap_traj``, ``eig``, ``figures``,
    its figures drawn in this thread."""
    names = list(ELASTIC_CONTROLLERS)
    rows_e, series_e = joined_study(tasks["study"]["elastic"])
    rows_r, series_r = joined_study(tasks["study"]["rigid"])
    figures = []
    for kind, series, rows in (("elastic", series_e, rows_e), ("rigid", series_r, rows_r)):
        figures += study_figures(out, kind, series, rows, names, ("T1", "T3"), dms,
                                 stem="fig_elastic_aware", what="elastic-aware laws", fig_format=fig_format)
    sens = []
    for zeta, meas, b_t, task in tasks["sens"]:
        rows = rows_e if task is None else joined_study(task)[0]
        sens += [dict(zeta=zeta, measurement=meas, b_t=b_t, **r) for r in rows]
    cap_traj = {kind: {c: h.result() for c, h in d.items()} for kind, d in tasks["cap"].items()}
    cap = {kind: {c: min(v.values()) for c, v in d.items()} for kind, d in cap_traj.items()}
    name = f"fig_elastic_aware_capacity.{fig_format}"
    capacity_figure(cap, float(params.dm_paper), out / name)
    figures.append(name)
    return dict(rows_e=rows_e, rows_r=rows_r, sens=sens, cap=cap, cap_traj=cap_traj,
                eig=tasks["eig"].result(), figures=figures)


def _total(rows, c, dm=None):
    sel = [r for r in rows if r["controller"] == c and (dm is None or r["dm"] == dm)]
    return (sum(r["iae_x"] + r["iae_y"] for r in sel), sum(r["isv_1"] + r["isv_2"] for r in sel),
            sum(r["stable"] for r in sel), len(sel))


def recommendation(paper_rows_e, paper_rows_r, new_rows_e):
    """``(pick, table, target)``: every controller's summed IAE/ISV and stable count on the
    elastic plant, the one to pick, and the target (smc-bs on the rigid plant)."""
    table = {}
    for c in dict.fromkeys(r["controller"] for r in paper_rows_e if not r["controller"].endswith("-tuned")):
        table[c + " (link)"] = _total(paper_rows_e, c)
    for c in dict.fromkeys(r["controller"] for r in new_rows_e):
        table[c + f" ({MEASUREMENT})"] = _total(new_rows_e, c)
    target = _total(paper_rows_r, "smc-bs")
    ok = {c: v for c, v in table.items() if v[2] == v[3] and v[3] > 0}
    pick = min(ok, key=lambda c: ok[c][0]) if ok else None
    return pick, table, target


def _fmt(v, digits=3):
    return "fail" if not np.isfinite(v) else f"{v:.{digits}g}"


def section_lines(params, sec, paper_rows_e, paper_rows_r):
    """The report's section, as lines of markdown."""
    names = list(ELASTIC_CONTROLLERS)
    pick, table, target = recommendation(paper_rows_e, paper_rows_r, sec["rows_e"])
    wf = FAST_RATIO * float(params.omega_r)
    P1 = jnp.asarray(PAPER_TRAJECTORIES["T1"][0], dtype=float)
    inertia_ratio = float(operational_inertia(params, P1, float(params.dm_paper))[1, 1]
                          / operational_inertia(params, P1)[1, 1])
    lines = [
        "## Beyond the paper: elastic-aware control",
        "",
        "Two laws designed for the elastic joint (issue 13), each on the controller interface "
        "(`biglide simulate --controller composite|cascade --measure both`):",
        "",
        "- `composite`: singular-perturbation composite control (Spong 1987) on `ctc`: the rigid "
        "law as the slow part, plus joint damping k_v (dq + d' - dq_a) and a motor reference "
        "holding the static and dynamic deflection, k_f (q + d - q_a), where k_t d + b_t d' = "
        "Gamma_t,d, the force the springs must transmit (the rigid law less the actuators' share).",
        "- `cascade`: the paper's `smc-bs` on the link with payload-shaped integral action (an "
        "estimated payload the law adds to the platform's mass) gives the desired joint force "
        "Gamma_t,d; a collocated motor loop around q + d (the same deflection reference) with "
        "the measured spring force fed forward delivers it.",
        "",
        f"Design: the slow (link) poles by pole placement at omega = {DEFAULT_OMEGA:g} rad/s <= "
        f"omega_r / 2 (a triple pole per axis; for `cascade` the boundary layer's slope gamma/eps "
        f"is counted inside it); the fast (joint) loop by one rule on the nominal joint "
        f"parameters (m_a, k_t, b_t; no payload): with the link held, the actuator's pair at "
        f"omega_f = {FAST_RATIO:g} omega_r = {wf:.0f} rad/s, damping ratio {FAST_DAMPING:g}. "
        "Measurement `both` (motor and link encoders); without the motor encoders the laws "
        "run as their slow part (`ctc`, the adaptive `smc-bs`). The controllers use the "
        "nominal model at damping ratio 0.3 in every run below. `cascade`'s switching term is "
        "small (gamma/eps is inside the pole bound): the payload is carried by its estimate, "
        "which the equilibrium start finds equal to the true payload and which also corrects "
        "the model's inertia. That is what `composite` (and `ctc`) lack: with the nominal "
        f"platform mass the operational inertia in y at T1's start is {inertia_ratio:.1f} times "
        "too small under the 0.816 kg payload, so the loop's gain in y is that much below "
        "the design, and a plain integral of the error follows the gravity load, which grows as "
        "C/y, only slowly.",
        "",
        "### Which controller to pick on this robot",
        "",
        "Summed over T1-T4 x dm in {0, 0.816} kg on the default elastic plant (damping ratio "
        f"{float(params.zeta_t):g}; the paper's laws with link measurement, the new ones with "
        f"`{MEASUREMENT}`), against the paper's smc-bs on the rigid plant at its default gains "
        "(issue 13's target). Stable implies inside the workspace and the actuators' stroke.",
        "",
        "| controller | stable | summed IAE (m s) | summed ISV (N² s) |",
        "|---|---|---|---|",
        f"| smc-bs on the rigid plant (target) | {target[2]}/{target[3]} | {_fmt(target[0])} | {_fmt(target[1])} |",
    ]
    for c, (iae, isv, n_ok, n) in table.items():
        lines.append(f"| {c} | {n_ok}/{n} | {_fmt(iae) if n_ok == n else 'fail'} | "
                     f"{_fmt(isv) if n_ok == n else 'fail'} |")
    if pick:
        v = table[pick]
        meets = v[0] <= target[0]
        lines += ["", f"**Pick: `{pick.split(' ')[0]}`** with measurement `{pick.split('(')[1][:-1]}`: "
                  f"the only controllers stable on all eight runs are "
                  f"{', '.join('`' + c + '`' for c, t in table.items() if t[2] == t[3])}, and of those it "
                  f"has the smallest summed IAE, {_fmt(v[0])} m s "
                  + (f"(at most the target's {_fmt(target[0])} m s: the target is met)" if meets
                     else f"(above the target's {_fmt(target[0])} m s: the target is not met)")
                  + f", with a summed ISV of {_fmt(v[1])} N² s."]
    else:
        lines += ["", "No controller is stable on all eight runs on the elastic plant."]
    lines += ["", "### T1-T4 on the elastic plant (`both`) and on the rigid plant", "",
              "| plant | controller | trajectory | dm (kg) | IAE x (m s) | IAE y (m s) | ISV 1 (N² s) "
              "| ISV 2 (N² s) | stable |", "|---|---|---|---|---|---|---|---|---|"]
    for kind, rows in (("elastic", sec["rows_e"]), ("rigid", sec["rows_r"])):
        for r in rows:
            st = "yes" if r["stable"] else f"no: {r['failure']} ({r['t_end']:.3f} s)"
            lines.append(f"| {kind} | {r['controller']} | {r['trajectory']} | {r['dm']:g} | "
                         f"{_fmt(r['iae_x'])} | {_fmt(r['iae_y'])} | {_fmt(r['isv_1'])} | "
                         f"{_fmt(r['isv_2'])} | {st} |")
    lines += ["", "### Sensitivity: joint damping ratio and measurement", "",
              "Stable runs out of 8 (T1-T4 x dm in {0, 0.816}), and the summed IAE where all are stable.", "",
              "| damping ratio | measurement | " + " | ".join(names) + " |",
              "|---|---|" + "---|" * len(names)]
    for zeta in ZETAS:
        for meas in SENS_MEASUREMENTS:
            cells = []
            for c in names:
                iae, _, n_ok, n = _total([r for r in sec["sens"] if r["zeta"] == zeta and r["measurement"] == meas], c)
                cells.append(f"{n_ok}/{n}" + (f", IAE {_fmt(iae)}" if n_ok == n else ""))
            lines.append(f"| {zeta:g} | {meas} | " + " | ".join(cells) + " |")
    lines += ["", "### Payload capacity", "",
              "The largest payload in [0, 0.816] kg tracked stably on each trajectory (elastic plant "
              f"with `{MEASUREMENT}`; -1: unstable already at dm = 0).", "",
              "| plant | controller | " + " | ".join(PAPER_TRAJECTORIES) + " | capacity (kg) |",
              "|---|---|" + "---|" * (len(PAPER_TRAJECTORIES) + 1)]
    for kind, d in sec["cap_traj"].items():
        for c, v in d.items():
            lines.append(f"| {kind} | {c} | " + " | ".join(f"{v[t]:.3f}" for t in PAPER_TRAJECTORIES)
                         + f" | {sec['cap'][kind][c]:.3f} |")
    lines += ["", "### Linearised closed-loop eigenvalues", "",
              f"The whole closed loop (elastic plant, `{MEASUREMENT}`, friction off, dm = 0) "
              "linearised at rest by automatic differentiation: the largest real part, the moduli "
              "of the six slowest eigenvalues (the design puts the slow loop's at omega = 10 rad/s) "
              "and of the six others (the deflection filter's pair at k_t / b_t = "
              f"{float(params.k_t) / float(params.b_t):.0f} rad/s and the joint loop; where the "
              "plant's damping differs from the nominal 0.3, its joint modes mix with them).", "",
              "| damping ratio | pose | controller | max real part (1/s) | slow |p| (rad/s) | fast |p| (rad/s) |",
              "|---|---|---|---|---|---|"]
    for r in sec["eig"]:
        lines.append(f"| {r['zeta']:g} | {r['pose']} | {r['controller']} | {r['max_real']:+.2f} | "
                     + ", ".join(f"{v:.1f}" for v in r["slow_abs"]) + " | "
                     + ", ".join(f"{v:.1f}" for v in r["fast_abs"]) + " |")
    lines += [""] + [f"![{f}]({f})" for f in sec["figures"]] + [""]
    return lines, (pick, table, target)
