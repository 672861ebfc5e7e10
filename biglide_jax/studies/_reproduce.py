"""The paper's comparison (5 controllers x T1-T4 x two payloads), and what it leaves out.

``reproduce`` runs, as batched calls:

1. the paper's study on the elastic plant with the default settings, and the same on
   the rigid plant beside it;
2. a sensitivity study over the joint damping ratio {0.1, 0.3, 0.6} and the measurement
   {link, motor};
3. the payload capacity of every controller on both plants (batched trisection);
4. the linearised closed-loop eigenvalues at the start poses, which explain the
   divergences, and the loop-at-a-time gain and phase margins of the paper's gains (and
   of the tuned ones) there;
5. beyond the paper, the same for the elastic-aware laws (``composite``, ``cascade``,
   measurement ``both``; ``_elastic_study.py``), and which controller to pick on this
   robot (a row of the claims table);

and writes ``metrics.csv``, ``metrics_rigid.csv``, ``sensitivity.csv``,
``capacity.csv``, figures like the paper's Figs 3-8, and ``report.md``.

A call of 8 members keeps one device busy, so the runs are tasks of one worker thread per
device (:class:`~biglide_jax.sim._workers.DeviceWorkers`), every run of a controller on
the same device (its programs are then compiled for that device alone: a program run on
two devices is compiled twice), and the figures are drawn in the caller's thread as their
runs come in. On the 2-core machine a warm run took 40-43 s against 51-52 s on one
device, a cold one 294 and 314 s against 353 and 500 s, the tables byte for byte the
same (BENCHMARKS.md, log row 78).
"""

from __future__ import annotations

import csv
import json
import pathlib
import threading
import time

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from ..analysis import margin_rows
from ..controllers import (
    DEFAULT_OMEGA, DEFAULT_SWITCHING_GAIN, PAPER_CONTROLLERS as CONTROLLERS, design_measurement,
    make_controller, payload_demand,
)
from ..io._plotting import capacity_figure, check_format
from ..model._params import Params, paper_params
from ..plants._modes import modes
from ..sim._batch import batch_devices
from ..sim._closedloop import linearised_eigenvalues
from ..sim._workers import DeviceWorkers
from ..trajectories._trajectories import PAPER_TRAJECTORIES
from ._capacity import payload_capacity
from ._elastic_study import (
    joined_study, n_rollouts, section_lines, section_results, section_tasks, study_figures,
)
from ._runs import study, with_zeta as _with_zeta
from ._simulate import make_plant
from ._table import CRITERIA_TYPES, typed_frame
from ._tuned import targets, tuned_gains_from_dir

METRIC_COLUMNS = ["controller", "trajectory", "dm", "iae_x", "iae_y", "isv_1", "isv_2", "stable", "failure"]
ZETAS = (0.1, 0.3, 0.6)
SENSITIVITY_MEASUREMENTS = ("link", "motor")  # the measurements of the sensitivity study


def _write_csv(path, rows, columns):
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})


def _overshoot(s):
    """Largest excursion (m) of the response past the set point along the move direction."""
    ts, P, P_ref = s["ts"], s["P"], s["P_ref"]
    ok = np.isfinite(ts)
    P, P_ref = P[ok], P_ref[ok]
    d = P_ref[-1] - P_ref[0]
    n = d / np.linalg.norm(d)
    return float(np.max(np.concatenate([[0.0], (P - P_ref[-1]) @ n])))


def _fmt(v, digits=3):
    if isinstance(v, float) and not np.isfinite(v):
        return "fail"
    return f"{v:.{digits}g}"


def _claims(rows_e, rows_r, series_e, series_r, cap):
    """The paper's claims, each with what this simulation shows."""
    out = []
    for plant, rows, series in (("elastic", rows_e, series_e), ("rigid", rows_r, series_r)):
        def total(c, dm, key="iae"):
            sel = [r for r in rows if r["controller"] == c and r["dm"] == dm]
            return sum(r[f"{key}_x"] + r[f"{key}_y"] for r in sel), sum(r["stable"] for r in sel)

        heavy = {c: total(c, 0.816) for c in CONTROLLERS}
        stable_all = {c: v for c, v in heavy.items() if v[1] == 4}
        best = min(stable_all, key=lambda c: stable_all[c][0]) if stable_all else None
        out.append((f"SMC-BS gives the best tracking under the payload ({plant} plant)",
                    "agrees" if best == "smc-bs" else "disagrees",
                    ("summed IAE over T1-T4 at dm = 0.816 kg: "
                     + ", ".join(f"{c} {_fmt(v[0])} ({v[1]}/4 stable)" for c, v in heavy.items())
                     + (f"; best stable on all four: {best}" if best else "; none is stable on all four"))))
        ovs = {c: max((_overshoot(series[(c, t, 0.0)]) for t in PAPER_TRAJECTORIES
                       if series[(c, t, 0.0)]["failure"] == ""), default=float("nan"))
               for c in CONTROLLERS}
        def worst(vals):
            vals = [v for v in vals if np.isfinite(v)]
            return max(vals) if vals else float("nan")

        pid_ov = worst([ovs["pid-joint"], ovs["pid-op"]])
        other_ov = worst([v for c, v in ovs.items() if not c.startswith("pid")] + [0.0])
        out.append((f"PID overshoots at dm = 0 ({plant} plant)",
                    "agrees" if np.isfinite(pid_ov) and pid_ov > 2 * other_ov else "disagrees",
                    "largest overshoot past the end point over the stable dm = 0 runs: "
                    + ", ".join(f"{c} {v * 1e3:.3g} mm" if np.isfinite(v) else f"{c} n/a (none stable)"
                                for c, v in ovs.items())))
        pid_stable = {c: total(c, 0.816)[1] for c in ("pid-joint", "pid-op")}
        out.append((f"PID is unstable with the payload ({plant} plant)",
                    "agrees" if all(v < 4 for v in pid_stable.values()) else "disagrees",
                    "stable runs of 4 at dm = 0.816 kg: "
                    + ", ".join(f"{c} {v}/4" for c, v in pid_stable.items())
                    + f"; payload capacity {', '.join(f'{c} {_fmt(cap[plant][c])} kg' for c in pid_stable)}"))
        # The payload's effect as the IAE it adds (a ratio is meaningless where the dm = 0
        # error is at solver tolerance, as on the rigid plant).
        added = {}
        for c in ("ctc", "smc", "smc-bs"):
            light, heavy_ = total(c, 0.0), total(c, 0.816)
            added[c] = heavy_[0] - light[0] if heavy_[1] == 4 and light[1] == 4 else float("inf")
        sens = added["smc-bs"] < min(added["ctc"], added["smc"])
        out.append((f"CTC and SMC are more sensitive to the payload than SMC-BS ({plant} plant)",
                    "agrees" if sens else "disagrees",
                    "IAE added by the payload, summed over T1-T4 (fail: not stable on all four "
                    "at both payloads): " + ", ".join(
                        f"{c} {_fmt(v)}" + (" m s" if np.isfinite(v) else "") for c, v in added.items())))
    return out


def _table(rows, plant):
    lines = [f"| controller | trajectory | dm (kg) | IAE x (m s) | IAE y (m s) | ISV 1 (N² s) | ISV 2 (N² s) | stable | failure (t) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        fail = f"{r['failure']} ({r['t_end']:.3f} s)" if not r["stable"] else ""
        lines.append(f"| {r['controller']} | {r['trajectory']} | {r['dm']} | {_fmt(r['iae_x'])} | "
                     f"{_fmt(r['iae_y'])} | {_fmt(r['isv_1'])} | {_fmt(r['isv_2'])} | "
                     f"{'yes' if r['stable'] else 'no'} | {fail} |")
    return "\n".join(lines)


TUNED_SUFFIX = "-tuned"


def _load_tuned(tuned_dir) -> dict:
    """``{plant: {controller: (gains, source)}}`` from a tune directory (or a directory of
    them), preferring for each plant the tunes made on it (``tuned_gains_from_dir``)."""
    return {kind: tuned_gains_from_dir(tuned_dir, plant=kind, with_source=True)
            for kind in ("elastic", "rigid")}


def _tuned_study(params, kind, tuned: dict, trajs, dms, *, progress=None):
    """``study`` for each tuned controller (one gain set for every trajectory), its rows and
    series labelled ``NAME-tuned``."""
    rows, series = [], {}
    for name, (g, _) in tuned.items():
        r, s = study(params, kind, [name], trajs, dms, gains={name: g}, progress=progress)
        rows += [dict(r_, controller=name + TUNED_SUFFIX) for r_ in r]
        series.update({(name + TUNED_SUFFIX, t, dm): v for (_, t, dm), v in s.items()})
    return rows, series


class _SharedProgress:
    """A progress bar the device workers' tasks update together."""

    def __init__(self, bar):
        self._bar, self._lock = bar, threading.Lock()

    def update(self, n=1):
        with self._lock:
            self._bar.update(n)

    def close(self):
        self._bar.close()


def reproduce(out_dir="results/reproduce", params: Params | None = None, *, progress: bool = True,
              capacity_iters: int = 6, tuned=None, fig_format: str = "png",
              engine="adaptive") -> pd.DataFrame:
    """Run the whole study and write its files into ``out_dir``.

    Returns the runs of the comparison on both plants as a DataFrame (``plant``,
    ``controller``, ``trajectory`` and ``failure`` str, ``dm``, the criteria and ``t_end``
    float, ``stable`` bool: the rows of ``metrics.csv`` and ``metrics_rigid.csv``), with
    the summary of ``summary.json`` in ``frame.attrs``. Figures are written as
    ``fig_format`` (png, pdf or svg).

    ``tuned``: a directory written by ``biglide tune`` (or a directory of such
    directories); its controllers join the comparison as ``NAME-tuned`` (one gain set for
    all trajectories) on both plants, in the metrics, figures, payload capacity and a
    report section against their pole-placement baselines.

    ``engine`` runs the studies whose time series are not plotted (the sensitivity study,
    the payload capacity; :func:`~biglide_jax.sim.run_members`).
    """
    check_format(fig_format)
    t_start = time.perf_counter()
    params = paper_params() if params is None else params
    tuned = _load_tuned(tuned) if tuned is not None else {"elastic": {}, "rigid": {}}
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ctrls, trajs, dms = list(CONTROLLERS), list(PAPER_TRAJECTORIES), [0.0, float(params.dm_paper)]
    dm_max = float(params.dm_paper)
    per_ctrl = len(trajs) * len(dms)
    n_tuned = len(tuned["elastic"]) + len(tuned["rigid"])
    n_runs = (len(ctrls) * per_ctrl * (2 + len(ZETAS) * len(SENSITIVITY_MEASUREMENTS) - 1)
              + 2 * len(ctrls) * 8 * (1 + capacity_iters)
              + n_tuned * (per_ctrl + 8 * (1 + capacity_iters))
              + n_rollouts(capacity_iters, len(trajs), len(dms)))
    bar = _SharedProgress(tqdm(total=n_runs, desc="reproduce", unit="rollout", disable=not progress))
    # Every run is a task of the device workers, submitted before any result is read, the
    # ones whose figures come first, each controller's on one device (the programs it
    # shares are compiled once); the figures are drawn here as their runs come in.
    with DeviceWorkers([(d,) for d in batch_devices()], name="biglide-reproduce") as workers:
        submit = workers.submit_for
        runs = {kind: [submit(c, study, params, kind, [c], trajs, dms, progress=bar) for c in ctrls]
                for kind in ("elastic", "rigid")}
        tuned_runs = {kind: {name: submit(name, _tuned_study, params, kind,
                                          {name: tuned[kind][name]}, trajs, dms, progress=bar)
                             for name in tuned[kind]}
                      for kind in ("elastic", "rigid")}
        sec_tasks = section_tasks(params, trajs=trajs, dms=dms, progress=bar, engine=engine,
                                  capacity_iters=capacity_iters, submit=submit)
        sens_tasks = []
        for zeta in ZETAS:
            pz = _with_zeta(params, zeta)
            for meas in SENSITIVITY_MEASUREMENTS:
                task = None if meas == "link" and abs(zeta - float(params.zeta_t)) < 1e-15 else [submit(
                    c, study, pz, "elastic", [c], trajs, dms, measurement=meas, progress=bar, n_save=0,
                    engine=engine) for c in ctrls]
                sens_tasks.append((zeta, meas, float(pz.b_t), task))
        cap_tasks = {kind: {c: submit(c, payload_capacity, params, kind, c, dm_max=dm_max,
                                      iters=capacity_iters, progress=bar, engine=engine) for c in ctrls}
                     for kind in ("elastic", "rigid")}
        for kind in ("elastic", "rigid"):
            for name, (g, _) in tuned[kind].items():
                cap_tasks[kind][name + TUNED_SUFFIX] = submit(
                    name, payload_capacity, params, kind, name, dm_max=dm_max,
                    iters=capacity_iters, progress=bar, gains={t: g for t in trajs},
                    measurement=design_measurement(name), engine=engine)
        eig_task = submit(None, _eigen_table, params)
        margin_task = submit(None, _margin_table, params, tuned["elastic"])

        rows_e, series_e = joined_study(runs["elastic"])
        rows_r, series_r = joined_study(runs["rigid"])
        tuned_rows, tuned_series = {}, {}
        for kind in ("elastic", "rigid"):
            tuned_rows[kind], tuned_series[kind] = joined_study(tuned_runs[kind].values())
        rows_e, rows_r = rows_e + tuned_rows["elastic"], rows_r + tuned_rows["rigid"]
        series_e, series_r = {**series_e, **tuned_series["elastic"]}, {**series_r, **tuned_series["rigid"]}
        figures = []
        for kind, series, rows in (("elastic", series_e, rows_e), ("rigid", series_r, rows_r)):
            labels = ctrls + [n + TUNED_SUFFIX for n in tuned[kind]]
            figures += study_figures(out, kind, series, rows, labels, ("T1", "T2"), dms, stem="fig",
                                     fig_format=fig_format)
        # Beyond the paper: the elastic-aware laws (measurement both), their own section
        sec = section_results(sec_tasks, params, out, dms=dms, fig_format=fig_format)
        _write_csv(out / "metrics.csv", rows_e + sec["rows_e"], METRIC_COLUMNS + ["t_end"])
        _write_csv(out / "metrics_rigid.csv", rows_r + sec["rows_r"], METRIC_COLUMNS + ["t_end"])

        sens_rows = []
        for zeta, meas, b_t, task in sens_tasks:
            rows = rows_e if task is None else joined_study(task)[0]
            sens_rows += [dict(zeta=zeta, measurement=meas, b_t=b_t, **r) for r in rows]
        _write_csv(out / "sensitivity.csv", sens_rows,
                   ["zeta", "measurement", "b_t"] + METRIC_COLUMNS + ["t_end"])

        cap_traj = {kind: {c: workers.wait(h) for c, h in d.items()} for kind, d in cap_tasks.items()}
        eig, margins = workers.wait(eig_task), workers.wait(margin_task)
    bar.close()
    cap = {kind: {c: min(v.values()) for c, v in d.items()} for kind, d in cap_traj.items()}
    with open(out / "capacity.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["plant", "controller", *trajs, "capacity_kg"])
        for kind, d in cap_traj.items():
            for c, v in d.items():
                w.writerow([kind, c, *(v[t] for t in trajs), cap[kind][c]])
        for kind, d in sec["cap_traj"].items():
            for c, v in d.items():
                w.writerow([kind, c, *(v[t] for t in trajs), sec["cap"][kind][c]])
    capacity_figure(cap, dm_max, out / f"fig_capacity.{fig_format}")
    figures.append(f"fig_capacity.{fig_format}")

    elapsed = time.perf_counter() - t_start
    new_lines, (pick, table, target) = section_lines(params, sec, rows_e, rows_r)
    claims = _claims(rows_e, rows_r, series_e, series_r, cap) + [_pick_claim(pick, table, target)]
    # a tuned elastic-aware law is compared with its own baseline, in the new section's rows
    with_new = dict(rows={"elastic": rows_e + sec["rows_e"], "rigid": rows_r + sec["rows_r"]},
                    cap={kind: {**cap[kind], **sec["cap"][kind]} for kind in cap})
    report = _report(params, rows_e, rows_r, sens_rows, cap, cap_traj, eig, claims, figures, elapsed,
                     tuned=tuned, margins=margins, extra=new_lines, with_new=with_new)
    (out / "report.md").write_text(report)
    summary = dict(out=str(out), rollouts=n_runs, seconds=round(elapsed, 1),
                   stable_elastic=sum(r["stable"] for r in rows_e if r["controller"] in ctrls),
                   stable_rigid=sum(r["stable"] for r in rows_r if r["controller"] in ctrls),
                   runs_per_plant=len(ctrls) * per_ctrl, capacity_kg=cap,
                   figures=len(figures) + len(sec["figures"]),
                   elastic_aware=dict(
                       pick=pick, capacity_kg=sec["cap"],
                       stable_elastic=sum(r["stable"] for r in sec["rows_e"]),
                       stable_rigid=sum(r["stable"] for r in sec["rows_r"]),
                       target_iae=target[0],
                       summed_iae={c: v[0] if v[2] == v[3] else None for c, v in table.items()},
                       summed_isv={c: v[1] if v[2] == v[3] else None for c, v in table.items()}))
    if n_tuned:
        summary["tuned"] = {kind: {n + TUNED_SUFFIX: dict(
            source=src, capacity_kg=cap[kind][n + TUNED_SUFFIX],
            stable=sum(r["stable"] for r in tuned_rows[kind] if r["controller"] == n + TUNED_SUFFIX))
            for n, (_, src) in d.items()} for kind, d in tuned.items()}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    runs = [dict(plant=kind, **r) for kind, rows in (("elastic", rows_e + sec["rows_e"]),
                                                     ("rigid", rows_r + sec["rows_r"])) for r in rows]
    return typed_frame(runs, {"plant": "str", "controller": "str", "trajectory": "str", "dm": "float64",
                              **CRITERIA_TYPES, "t_end": "float64"}, summary)


def _margin_table(params, tuned_elastic: dict) -> list[dict]:
    """Loop-at-a-time margins on the elastic plant at T1's and T2's start: the paper's
    gains, and the tuned ones (one gain set for both poses) as ``NAME-tuned``."""
    rows = margin_rows(params, label="pole placement")
    if tuned_elastic:
        tuned_rows = margin_rows(params, {n: g for n, (g, _) in tuned_elastic.items()}, label="tuned")
        rows += [dict(r, controller=r["controller"] + TUNED_SUFFIX) for r in tuned_rows]
    return rows


def _margin_lines(rows) -> list[str]:
    """The report's margin table: per controller and pose, gain margin (dB) and phase margin
    (deg) of each actuator's loop, and the closed-loop bandwidth of the axis of the same index."""

    def cell(v, fmt):
        return "none" if v is None else format(v, fmt)

    lines = [
        "Gain and phase margins of each actuator's loop (broken at that actuator's force, the "
        "other actuator's loop closed; python-control's `margin`), same plant as the eigenvalue "
        "table, at damping ratio 0.3; `none`: no crossover; a negative margin in dB is the gain "
        "reduction the loop needs. The bandwidth is the closed loop's, reference to true pose, of "
        "axis x (actuator 1) and y (actuator 2). See `biglide bode` for the figures.",
        "",
        "| controller | pose | actuator | gain margin (dB) | at (rad/s) | phase margin (deg) | at (rad/s) "
        "| bandwidth (rad/s) | closed loop |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['controller']} | {r['pose']} | {r['actuator']} | {cell(r['gain_margin_db'], '+.1f')} | "
            f"{cell(r['phase_crossover'], '.1f')} | {cell(r['phase_margin_deg'], '+.0f')} | "
            f"{cell(r['gain_crossover'], '.1f')} | {r['axis']} {cell(r['bandwidth'], '.1f')} | "
            f"{'stable' if r['closed_loop_stable'] else 'unstable'} |")
    return lines + [""]


def _eigen_table(params):
    """Largest real part of the linearised closed-loop eigenvalues at T1's and T2's start."""
    rows = []
    poses = {"T1 start (-0.04, 0.025)": PAPER_TRAJECTORIES["T1"][0],
             "T2 start (-0.04, 0.060)": PAPER_TRAJECTORIES["T2"][0]}
    for zeta in ZETAS:
        pz = _with_zeta(params, zeta)
        for label, P0 in poses.items():
            # Friction off: the smooth law's slope at v = 0 (Gfs/v_eps) is an artefact of the
            # smoothing that would pose as damping; during a move it is not there.
            plant = make_plant(pz, "elastic", 0.0, friction="none")
            vals = {}
            for c in CONTROLLERS:
                ctrl = make_controller(c, params)
                ev, flag = linearised_eigenvalues(plant, ctrl, ctrl.default_gains(DEFAULT_OMEGA, P0), P0)
                vals[c] = float(np.max(np.asarray(ev).real))
            rows.append((zeta, label, vals))
    return rows


def _tuned_section(rows_by_plant: dict, cap: dict, tuned: dict) -> list[str]:
    """Report lines: each tuned controller against its pole-placement baseline, per plant."""
    lines = [
        "## Tuned controllers (`--tuned`)",
        "",
        "Gains from `biglide tune`, one gain set for all four trajectories, against the "
        "pole-placement baseline of the same controller in the tables above. The IAE and ISV "
        "ratios are the summed criteria over the scenarios where the baseline is stable (n/a "
        "where it is stable in none, or where the tuned gains fail in one of them).",
        "",
        "| plant | controller | tuned on (directory) | stable: baseline -> tuned | summed IAE / baseline's "
        "| summed ISV / baseline's | payload capacity (kg): baseline -> tuned |",
        "|---|---|---|---|---|---|---|",
    ]
    for kind, d in tuned.items():
        rows = rows_by_plant[kind]
        for name, (_, src) in d.items():
            base = [r for r in rows if r["controller"] == name]
            tun = [r for r in rows if r["controller"] == name + TUNED_SUFFIX]
            tg = targets(base, tun, cap[kind][name], cap[kind][name + TUNED_SUFFIX])

            def ratio(v):
                return "n/a" if v is None else f"{v:.3f}"

            lines.append(
                f"| {kind} | {name} | {src['plant']}{' (strict)' if src['strict'] else ''} "
                f"(`{src['dir']}`) | {tg['baseline_stable']}/{tg['n']} -> {tg['tuned_stable']}/{tg['n']} | "
                f"{ratio(tg['iae_ratio'])} | {ratio(tg['isv_ratio'])} | "
                f"{_fmt(cap[kind][name])} -> {_fmt(cap[kind][name + TUNED_SUFFIX])} |")
    return lines + [""]


def _pick_claim(pick, table, target):
    """The claims table's row on which controller to pick (beyond the paper)."""
    if pick is None:
        return ("Which controller to pick on this robot (beyond the paper)", "none",
                "no controller is stable on all eight runs T1-T4 x dm {0, 0.816} on the elastic plant")
    iae, isv = table[pick][0], table[pick][1]
    others = [c for c, v in table.items() if v[2] == v[3] and c != pick]
    return ("Which controller to pick on this robot (beyond the paper)", f"`{pick}`",
            f"stable on all eight runs on the elastic plant with the smallest summed IAE "
            f"({_fmt(iae)} m s, ISV {_fmt(isv)} N² s"
            + (f"; also stable on all eight: {', '.join(others)}" if others else "; no other is")
            + f"); target (smc-bs on the rigid plant): {_fmt(target[0])} m s, "
            + ("met" if iae <= target[0] else "not met")
            + "; see the section Beyond the paper")


def _report(params, rows_e, rows_r, sens_rows, cap, cap_traj, eig, claims, figures, elapsed,
            tuned=None, margins=(), extra=(), with_new=None):
    m_ref = modes(params)
    m_low = modes(params, PAPER_TRAJECTORIES["T1"][0])
    m_pay = modes(params, PAPER_TRAJECTORIES["T1"][0], float(params.dm_paper))
    demand = {t: float(np.max(np.asarray(payload_demand(params, P0, float(params.dm_paper)))))
              for t, (P0, _, _) in PAPER_TRAJECTORIES.items()}
    lines = [
        "# Reproduction of the paper's comparison",
        "",
        f"Generated by `biglide reproduce` in {elapsed:.0f} s. Every number below was computed in "
        "this run; nothing is copied from the paper.",
        "",
        "## Set-up",
        "",
        f"- Elastic plant (the default): joints calibrated so the lower elastic mode is "
        f"{m_ref.elastic_rad_s[0]:.2f} rad/s at ({float(params.x_ref):g}, {float(params.y_ref):g}) "
        f"(k_t = {float(params.k_t):.2f} N/m, b_t = {float(params.b_t):.3f} N s/m for damping ratio "
        f"{float(params.zeta_t):g}); link-side measurement; smooth Stribeck friction; the controllers "
        "use the nominal model without payload. At T1's start pose the modes are "
        f"{m_low.elastic_rad_s.round(1).tolist()} rad/s, with the 0.816 kg payload "
        f"{m_pay.elastic_rad_s.round(1).tolist()} rad/s.",
        "- Rigid plant beside it: the nominal model with m + dm, ideal measurement, no friction.",
        f"- Gains: pole placement at omega = {DEFAULT_OMEGA:g} rad/s (MODEL.md); a triple pole at -omega "
        "for pid-joint, pid-op and ctc, a double pole for smc, natural frequency omega for smc-bs "
        "(K = beta = sqrt(omega^2 - 1)).",
        f"- Switching gains: gamma (smc-bs) and eta (smc) = {DEFAULT_SWITCHING_GAIN:g} m/s^2. They must "
        "dominate the acceleration the nominal model lacks to carry the payload, "
        "|(J^T M)^-1 (0, dm g)|, which for dm = 0.816 kg is "
        + ", ".join(f"{t} start {v:.1f}" for t, v in demand.items())
        + " m/s^2: 40 is a margin of 1.7 over the worst pose (at y = 0.025 m the operational inertia "
        "in y is smallest). With 20, smc-bs has no rest state holding T1's start pose on the rigid "
        "plant. The tanh width is eps = 0.05 m/s.",
        "- Start: the closed loop at rest holding the start pose (root solve), reference frozen.",
        "- Criteria: IAE and ISV integrated as ODE states over [0, 2] s; a failed run is "
        "reported as `fail` with its reason and time.",
        "",
        "## Results on the elastic plant (defaults)",
        "",
        _table(rows_e, "elastic"),
        "",
        "## Results on the rigid plant",
        "",
        _table(rows_r, "rigid"),
        "",
        "## Why the elastic plant diverges: the joint resonance",
        "",
        "Largest real part (1/s) of the eigenvalues of the closed loop linearised at rest "
        "(no payload, link measurement, friction off); positive means the loop is unstable at "
        "that pose however small the motion.",
        "",
        "| damping ratio | pose | " + " | ".join(CONTROLLERS) + " |",
        "|---|---|" + "---|" * len(CONTROLLERS),
    ]
    for zeta, label, vals in eig:
        lines.append(f"| {zeta:g} | {label} | " + " | ".join(f"{v:+.2f}" for v in vals.values()) + " |")
    lines += [""]
    if margins:
        lines += _margin_lines(margins)
    lines += [
        "The measurement is on the linkage and the force acts on the actuator through the "
        "spring: a non-collocated loop. With the actuator carrying half the cart mass (m_a = "
        f"{float(params.m_a):g} kg) the phase of the plant drops by 180 degrees across the "
        "resonance, and the controllers' derivative action (3 omega m_eq for PID, the M(P) "
        "k_d term for CTC, and for the sliding modes the boundary layer's gain gamma/eps = "
        f"{DEFAULT_SWITCHING_GAIN / 0.05:g} 1/s on S) still has gain there. omega <= omega_r/2 "
        "is therefore not enough unless the joint is well damped: the table shows the loops "
        "turning stable as the damping ratio rises to 0.6, the sliding modes last, because "
        "their boundary layer adds a gain of gamma/eps to the loop: they are the least stable of all.",
        "",
        "## Sensitivity: joint damping and measurement",
        "",
        "Stable runs out of 8 (T1-T4 x dm in {0, 0.816}) per controller.",
        "",
        "| damping ratio | measurement | " + " | ".join(CONTROLLERS) + " |",
        "|---|---|" + "---|" * len(CONTROLLERS),
    ]
    for zeta in ZETAS:
        for meas in SENSITIVITY_MEASUREMENTS:
            sel = [r for r in sens_rows if r["zeta"] == zeta and r["measurement"] == meas]
            counts = [sum(r["stable"] for r in sel if r["controller"] == c) for c in CONTROLLERS]
            lines.append(f"| {zeta:g} | {meas} | " + " | ".join(f"{n}/8" for n in counts) + " |")
    reasons = {}
    for r in sens_rows:
        if r["measurement"] == "motor" and not r["stable"]:
            reasons[r["failure"]] = reasons.get(r["failure"], 0) + 1
    lines += [
        "",
        "Per trajectory and payload (`sensitivity.csv` has every criterion):",
        "",
        "| damping ratio | measurement | controller | " + " | ".join(
            f"{t} dm={dm:g}" for t in PAPER_TRAJECTORIES for dm in (0.0, float(params.dm_paper))) + " |",
        "|---|---|---|" + "---|" * 8,
    ]
    for zeta in ZETAS:
        for meas in SENSITIVITY_MEASUREMENTS:
            for c in CONTROLLERS:
                sel = {(r["trajectory"], r["dm"]): r for r in sens_rows
                       if r["zeta"] == zeta and r["measurement"] == meas and r["controller"] == c}
                cells = ["ok" if sel[(t, dm)]["stable"] else sel[(t, dm)]["failure"]
                         for t in PAPER_TRAJECTORIES for dm in (0.0, float(params.dm_paper))]
                lines.append(f"| {zeta:g} | {meas} | {c} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "- Damping: a more damped joint (0.6) takes the resonance's peak down and most loops "
        "become stable; a lightly damped one (0.1) destabilises every controller.",
        "- `motor` measurement: the controllers see P_hat = DGM(q_a). The joints' static sag under "
        f"gravity (about the gravity load over k_t, {float(params.k_t):.0f} N/m) is invisible to them and "
        "is amplified by C/y near the low singularity: at T1 and T3 (y = 0.025 m) the sag of the "
        "two joints pushes the true pose below y = 0, so no rest state holding the start pose "
        "exists (`no_equilibrium`), and the robot falls. Failure reasons with motor "
        "measurement: " + ", ".join(f"{k} x{v}" for k, v in sorted(reasons.items())) + ".",
        "",
        "## Payload capacity",
        "",
        "The largest payload in [0, 0.816] kg each controller tracks T1-T4 with (batched "
        "trisection, resolution 0.816/3^6 = 1.1 g); -1 means unstable already at dm = 0.",
        "",
        "| plant | controller | " + " | ".join(PAPER_TRAJECTORIES) + " | capacity (kg) |",
        "|---|---|" + "---|" * (len(PAPER_TRAJECTORIES) + 1),
    ]
    for kind, d in cap_traj.items():
        for c, v in d.items():
            lines.append(f"| {kind} | {c} | " + " | ".join(f"{v[t]:.3f}" for t in PAPER_TRAJECTORIES)
                         + f" | {cap[kind][c]:.3f} |")
    lines += [
        "",
        "![capacity](" + next((f for f in figures if f.startswith("fig_capacity")), "fig_capacity.png") + ")",
        "",
        "## The paper's claims",
        "",
        "| claim | our simulation | evidence |",
        "|---|---|---|",
    ]
    for claim, verdict, evidence in claims:
        lines.append(f"| {claim} | {verdict} | {evidence} |")
    lines += [
        "",
        "Where we disagree, the reasons are the ones above: on the elastic plant calibrated to "
        "the paper's 29 rad/s with a 0.3 damping ratio, the pole-placement gains are unstable with "
        "link measurement near the low singularity (the eigenvalue table), so no controller "
        "reproduces the paper's clean responses on all four trajectories. On the rigid plant, "
        "where the model is exact but for the payload, the controllers that carry the full "
        f"{float(params.dm_paper):g} kg on T1-T4 are: "
        + (", ".join(c for c, v in cap["rigid"].items() if v >= float(params.dm_paper)) or "none")
        + ".",
        "",
    ]
    if tuned and any(tuned.values()):
        w = with_new or dict(rows={"elastic": rows_e, "rigid": rows_r}, cap=cap)
        lines += _tuned_section(w["rows"], w["cap"], tuned)
    lines += list(extra)
    lines += [
        "## Figures",
        "",
    ]
    for f in figures:
        lines.append(f"![{f}]({f})")
        lines.append("")
    return "\n".join(lines)
