"""Issue 13's target: an elastic-aware law on the default elastic plant against smc-bs on the rigid one.

    python experiments/elastic_target.py [--zeta 0.3] [--measure both] [--controllers composite,cascade]

For each controller, T1-T4 x dm in {0, 0.816} kg from the closed loop's rest state
(pole placement at omega = 10 rad/s), on the elastic plant (smooth friction, the given
measurement), beside the paper's smc-bs with its default gains on the rigid plant. Prints
one row per run and, per controller, the summed IAE (x + y over T1-T4, per payload and
over both), the summed ISV and how many runs are stable (stable implies inside the
workspace and the actuators' stroke |q_a| <= 0.2 m: leaving either is a failure).
"""

from __future__ import annotations

import argparse
import json

import biglide_jax as bj
from biglide_jax.sim import criteria_rows, run_batch


def runs(params, kind, name, measurement="link", omega=10.0, model=None):
    ctrl = bj.make_controller(name, params if model is None else model)
    members = [(t, dm) for t in bj.PAPER_TRAJECTORIES for dm in (0.0, float(params.dm_paper))]
    trajs = [bj.paper_trajectory(t) for t, _ in members]
    plants = [bj.make_plant(params, kind, dm, measurement=measurement) for _, dm in members]
    gains = [ctrl.default_gains(omega, tr.start) for tr in trajs]
    out = run_batch(plants, ctrl, gains, trajs)
    return [dict(controller=name, plant=kind, trajectory=t, dm=dm, **r)
            for (t, dm), r in zip(members, criteria_rows(out))]


def summary(rows):
    def tot(sel, key):
        return sum(r[f"{key}_x" if key == "iae" else f"{key}_1"] + r[f"{key}_y" if key == "iae" else f"{key}_2"]
                   for r in sel)
    out = {}
    for dm in sorted({r["dm"] for r in rows}):
        sel = [r for r in rows if r["dm"] == dm]
        out[f"iae_dm{dm:g}"] = tot(sel, "iae")
        out[f"isv_dm{dm:g}"] = tot(sel, "isv")
    out["iae_total"] = tot(rows, "iae")
    out["isv_total"] = tot(rows, "isv")
    out["stable"] = f"{sum(r['stable'] for r in rows)}/{len(rows)}"
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--zeta", type=float, default=None, help="joint damping ratio of the plant (default 0.3)")
    ap.add_argument("--measure", default="both", choices=list(bj.MEASUREMENTS))
    ap.add_argument("--controllers", default=",".join(bj.ELASTIC_CONTROLLERS))
    args = ap.parse_args(argv)
    nominal = bj.paper_params()
    params = nominal
    if args.zeta is not None:
        params = nominal.replace(zeta_t=args.zeta, b_t=bj.calibrate_damping(nominal, args.zeta))
    allrows = runs(nominal, "rigid", "smc-bs")
    results = {"smc-bs (rigid)": summary(allrows)}
    for name in args.controllers.split(","):
        rows = runs(params, "elastic", name, args.measure, model=nominal)
        allrows += rows
        results[f"{name} (elastic, {args.measure})"] = summary(rows)
    for r in allrows:
        print(f"{r['controller']:10s} {r['plant']:8s} {r['trajectory']} dm={r['dm']:<6g} "
              f"IAE {r['iae_x']:.4g} {r['iae_y']:.4g}  ISV {r['isv_1']:.4g} {r['isv_2']:.4g}  "
              f"{'ok' if r['stable'] else r['failure'] + ' at %.3f s' % r['t_end']}")
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
