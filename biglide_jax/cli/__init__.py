"""The ``biglide`` command: a thin layer that parses, validates, calls the library, prints.

Every library error (bad parameter, pose, gain, name) becomes a one-line message on
stderr and exit code 2; no traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys

from ..io._json import jsonable as _clean

EPILOG_POSE = "Negative numbers need '=': --pose=-0.02,0.04 (argparse reads '-0.02' as an option otherwise)."


def _pair(text: str):
    try:
        parts = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not two numbers X,Y (metres)") from None
    if len(parts) != 2 or not all(math.isfinite(v) for v in parts):
        raise argparse.ArgumentTypeError(f"{text!r} is not two finite numbers X,Y (metres)")
    return parts


def _number(text: str):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} must be finite")
    return v


def _load_params(args):
    import biglide_jax as bj

    return bj.load_params(args.params) if args.params else bj.paper_params()


# --------------------------------------------------------------------------- params
def cmd_params(args):
    import biglide_jax as bj

    p = _load_params(args)
    values = p.as_dict()
    if args.json:
        print(json.dumps(values))
        return 0
    print(f"{'name':<9} {'value':>14}  {'unit':<7} {'source':<11} meaning")
    for name in bj.PARAM_NAMES:
        info = bj.PARAM_INFO[name]
        mark = "*" if info.source != "paper" else " "
        print(f"{name:<9} {values[name]:>14.8g}  {info.unit:<7} {info.source + mark:<11} {info.meaning}")
    print("\n* not given by the paper; why each value was chosen:")
    for name in bj.PARAM_NAMES:
        info = bj.PARAM_INFO[name]
        if info.source != "paper":
            print(f"  {name}: {info.reason}")
    return 0


# --------------------------------------------------------------------------- modes
def cmd_modes(args):
    import numpy as np

    import biglide_jax as bj

    p = _load_params(args)
    pose = args.pose if args.pose is not None else [float(p.x_ref), float(p.y_ref)]
    m = bj.modes(p, pose, args.dm if args.dm is not None else 0.0)
    if args.map or args.map_plot:
        xs = np.linspace(-0.04, 0.04, 5)
        ys = np.array([0.015, 0.02, 0.025, 0.03, 0.04, 0.05, 0.06, 0.065])
        dms = [0.0, 0.2, 0.4, float(p.dm_paper)]
        grid = bj.mode_map(p, xs, ys, dms)
        if not args.json:
            print("lower elastic mode (rad/s) over y (rows) and payload (columns), at x = 0:")
            print("   y (m) " + "".join(f"  dm={d:<6g}" for d in dms))
            for j, y in enumerate(ys):
                print(f"  {y:6.3f} " + "".join(f"  {grid[k, j, 2, 0]:9.2f}" for k in range(len(dms))))
            spread = grid[0, :, :, 0]
            print(f"over x in [-0.04, 0.04] at dm = 0 the lower mode varies by at most "
                  f"{np.max(spread.max(axis=1) - spread.min(axis=1)):.3g} rad/s at fixed y")
        if args.map_plot:
            from ..io._plotting import plt

            fig, ax = plt.subplots(figsize=(7, 4.5))
            for k, d in enumerate(dms):
                ax.plot(ys * 1e3, grid[k, :, 2, 0], "o-", label=f"lower, dm = {d:g} kg")
                ax.plot(ys * 1e3, grid[k, :, 2, 1], "x--", color=f"C{k}", alpha=0.6)
            ax.axhline(float(p.omega_r), color="k", lw=0.8, ls=":")
            ax.set(xlabel="y (mm), x = 0", ylabel="elastic modes (rad/s)",
                   title="elastic modes over the workspace (solid: lower, dashed: upper)")
            ax.legend(fontsize=8)
            ax.grid(alpha=0.3)
            fig.tight_layout()
            fig.savefig(args.map_plot, dpi=110)
            print(f"wrote {args.map_plot}")
    out = dict(modes_rad_s=m.elastic_rad_s.tolist(), omega_sq=m.omega_sq.tolist(),
               k_t=float(p.k_t), b_t=float(p.b_t), pose=m.pose.tolist(), dm=m.dm,
               damping_ratio_lower=bj.lower_mode_damping_ratio(p, m.pose, m.dm))
    if args.json:
        print(json.dumps(_clean(out)))
    else:
        print(f"pose ({m.pose[0]:g}, {m.pose[1]:g}) m, payload dm = {m.dm:g} kg, k_t = {float(p.k_t):.6g} N/m")
        print(f"elastic modes: {m.elastic_rad_s[0]:.4f} and {m.elastic_rad_s[1]:.4f} rad/s "
              f"(lower-mode damping ratio {out['damping_ratio_lower']:.3f})")
        print(f"rigid-body eigenvalues omega^2: {m.omega_sq[0]:.4g}, {m.omega_sq[1]:.4g} rad^2/s^2 "
              "(x translation; y under constant forces, negative: not held)")
    return 0


# --------------------------------------------------------------------------- simulate
def _gains_arg(text):
    if text is None:
        return None
    path = pathlib.Path(text)
    from .._errors import GainError

    if not text.lstrip().startswith("{") and path.suffix == ".json":
        if not path.is_file():
            raise GainError(f"gains file {text!r} does not exist")
        text = path.read_text()
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise GainError(f"--gains is not valid JSON ({err}); expected e.g. '{{\"k\": 9.95, \"gamma\": [40, 40]}}'") from None
    if not isinstance(data, dict):
        raise GainError("--gains must be a JSON object of gain keys")
    return data


def cmd_simulate(args):
    import numpy as np

    import biglide_jax as bj

    p = _load_params(args)
    if args.trajectory is None and args.start_pose is None and args.end_pose is None:
        args.trajectory = "T1"
    traj = bj.make_trajectory(p, args.trajectory, start=args.start_pose, end=args.end_pose,
                              move_time=args.move_time, horizon=args.horizon)
    solver = bj.SolverConfig(rtol=args.rtol, atol=args.atol, dt=args.dt,
                             solver=args.solver or ("rk4" if args.dt else "tsit5"))
    n_save = 401 if (args.plot or args.save) else 0
    res = bj.simulate(args.controller, traj, params=p, plant=args.plant, dm=args.dm,
                      measurement=args.measure, friction=args.friction, omega=args.omega,
                      gains=_gains_arg(args.gains), sign=args.sign, sample_rate=args.sample_rate,
                      start=args.start, solver=solver, n_save=n_save, allow_fast=args.allow_fast)
    crit = res.criteria()
    name = args.trajectory or f"({traj.P0[0]:g},{traj.P0[1]:g})->({traj.P1[0]:g},{traj.P1[1]:g})"
    if args.plot:
        from ..io._plotting import simulation_figure

        simulation_figure(res, f"{args.controller}, {args.plant} plant, {name}, dm = {args.dm:g} kg",
                          args.plot)
    if args.save:
        _save_series(res, args.save)
    if not args.json:
        print(f"{args.controller} on the {args.plant} plant ({args.measure} measurement), {name}, "
              f"dm = {args.dm:g} kg, start = {args.start}")
        print("gains: " + ", ".join(f"{k} = {np.round(v, 6).tolist()}" for k, v in res.gains.items()))
        if res.stable:
            print(f"IAE x = {crit['iae_x']:.6g} m s, IAE y = {crit['iae_y']:.6g} m s, "
                  f"ISV 1 = {crit['isv_1']:.6g} N^2 s, ISV 2 = {crit['isv_2']:.6g} N^2 s")
        else:
            print(f"UNSTABLE: {crit['failure_text']} at t = {res.t_end:.4f} s")
        for f in (args.plot, args.save):
            if f:
                print(f"wrote {f}")
    out = dict(controller=args.controller, trajectory=name, plant=args.plant, measure=args.measure,
               dm=args.dm, start=args.start, **crit, gains=res.gains,
               poles=[[complex(z) for z in row] for row in res.poles])
    if args.json:
        print(json.dumps(_clean(out)))
    return 0


def _save_series(res, path):
    import numpy as np

    path = pathlib.Path(path)
    ok = np.isfinite(res.ts)
    cols = {"t": res.ts[ok], "x": res.P[ok, 0], "y": res.P[ok, 1], "x_ref": res.P_ref[ok, 0],
            "y_ref": res.P_ref[ok, 1], "Gamma_1": res.force[ok, 0], "Gamma_2": res.force[ok, 1]}
    if path.suffix == ".npz":
        np.savez(path, **cols)
    elif path.suffix == ".parquet":
        import pandas as pd

        pd.DataFrame(cols).to_parquet(path)
    else:
        import pandas as pd

        pd.DataFrame(cols).to_csv(path, index=False)


# --------------------------------------------------------------------------- reproduce
def cmd_reproduce(args):
    from ..studies._reproduce import reproduce

    p = _load_params(args)
    summary = reproduce(args.out, p, progress=not args.no_progress, capacity_iters=args.capacity_iters,
                        tuned=args.tuned)
    print(f"wrote {summary['out']}/metrics.csv, metrics_rigid.csv, sensitivity.csv, capacity.csv, "
          f"{summary['figures']} figures and report.md in {summary['seconds']} s")
    print(f"stable runs: elastic {summary['stable_elastic']}/{summary['runs_per_plant']}, "
          f"rigid {summary['stable_rigid']}/{summary['runs_per_plant']}")
    if args.json:
        print(json.dumps(_clean(summary)))
    return 0


# --------------------------------------------------------------------------- eval
def _write_table(rows, path):
    import pandas as pd

    path = pathlib.Path(path)
    frame = pd.DataFrame(rows)
    if path.suffix.lower() == ".parquet":
        frame.to_parquet(path, index=False)
    elif path.suffix.lower() == ".csv":
        frame.to_csv(path, index=False)
    else:
        from .._errors import ConfigError

        raise ConfigError(f"--out {str(path)!r}: unknown format {path.suffix!r}; allowed: .csv, .parquet")


def cmd_eval(args):
    from tqdm.auto import tqdm

    from ..studies._eval import evaluate, parse_gain_table, read_table
    from .._errors import ConfigError

    p = _load_params(args)
    if pathlib.Path(args.out).suffix.lower() not in (".csv", ".parquet"):
        raise ConfigError(f"--out {args.out!r}: unknown format; allowed: .csv, .parquet")
    table = parse_gain_table(read_table(args.gains), args.controller, skip_invalid=args.skip_invalid,
                             source=f"gains file {args.gains!r}")
    for msg in table.problems.values():
        print(f"skipped: {msg}", file=sys.stderr)
    trajs = [t.strip().upper() for t in args.trajectories.split(",") if t.strip()]
    from ..trajectories._trajectories import paper_trajectory

    for t in trajs:
        paper_trajectory(t)
    from ..studies._simulate import check_payload

    dms = [check_payload(v) for v in args.dm.split(",")]
    n = int(table.valid.sum()) * len(trajs) * len(dms)
    bar = tqdm(total=n, desc=f"eval {args.controller}", unit="rollout", disable=args.no_progress)
    res = evaluate(args.controller, table, trajectories=trajs, dms=dms, params=p, plant=args.plant,
                   measurement=args.measure, sign=args.sign, lanes=args.lanes, progress=bar)
    bar.close()
    _write_table(res["rows"], args.out)
    stable = sum(r["stable"] for r in res["rows"])
    print(f"wrote {len(res['rows'])} rows to {args.out} ({res['rollouts']} rollouts, {stable} stable, "
          f"{int((~table.valid).sum())} gain rows skipped) in {res['seconds']:.1f} s; "
          f"marginal throughput {res['marginal_rollouts_per_s']:.0f} rollouts/s")
    return 0


# --------------------------------------------------------------------------- sweep
def cmd_sweep(args):
    from ..studies._sweep import run_sweep

    p = _load_params(args)
    from ..studies._sweep import load_config

    cfg = load_config(args.config, {"chunk": args.chunk} if args.chunk else None)
    gains = _gains_arg(args.gains) if args.gains else None
    try:
        summary = run_sweep(args.controller, args.out, samples=args.samples, seed=args.seed, gains=gains,
                            config=cfg, params=p, progress=not args.no_progress, sign=args.sign)
    except KeyboardInterrupt:
        done = len(list(pathlib.Path(args.out, "chunks").glob("part-*.parquet")))
        print(f"biglide sweep: interrupted; {done} finished chunk(s) kept in {args.out}/chunks; "
              "rerun the same command to resume", file=sys.stderr)
        return 130
    print(f"wrote {args.out}/results.parquet ({summary['rollouts']} rollouts), summary.json, "
          f"criteria.png, failure_map.png; failure rate {summary['failure_rate']:.3f}; "
          f"marginal throughput {summary['marginal_rollouts_per_s']:.0f} rollouts/s this run")
    if args.json:
        print(json.dumps(_clean(summary)))
    return 0


# --------------------------------------------------------------------------- parser
def build_parser():
    from ..sim._closedloop import SOLVERS, STARTS
    from ..controllers import CONTROLLERS, DEFAULT_OMEGA, SIGN_MODES
    from ..plants._elastic import FRICTIONS, MEASUREMENTS
    from ..studies._simulate import PLANTS
    from ..trajectories._trajectories import PAPER_TRAJECTORIES

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--params", metavar="FILE",
                        help="TOML or JSON file of parameter overrides (name = value); see `biglide params`")

    parser = argparse.ArgumentParser(
        prog="biglide",
        description="Differentiable simulator and gain tuner for the Biglide parallel robot "
                    "with elastic joints (see README.md).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sp = sub.add_parser("params", parents=[common], help="list every parameter, its unit and source",
                        description="List the parameters (paper Table 1 and this project's assumptions, "
                                    "marked *), with units and the reason for each assumption.")
    sp.add_argument("--json", action="store_true",
                    help="print one JSON object {name: value} (usable as a --params file)")
    sp.set_defaults(func=cmd_params)

    sp = sub.add_parser("modes", parents=[common], help="elastic modal frequencies at a pose",
                        description="Linearise the elastic plant at rest (actuator forces held) and print "
                                    "its two elastic modes. " + EPILOG_POSE)
    sp.add_argument("--pose", type=_pair, metavar="X,Y", help="pose in metres (default: the reference pose)")
    sp.add_argument("--dm", type=_number, metavar="KG", help="payload added to the platform (default 0)")
    sp.add_argument("--map", action="store_true", help="also print the lower mode over y and payload")
    sp.add_argument("--map-plot", metavar="FILE.png", help="write a figure of the modes over y and payload")
    sp.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    sp.set_defaults(func=cmd_modes)

    sp = sub.add_parser(
        "simulate", parents=[common], help="one closed-loop simulation and its IAE/ISV criteria",
        description="Simulate one controller on one reference and print IAE and ISV. "
                    "A run that leaves the workspace or its stroke reports stable: false and why. "
                    + EPILOG_POSE,
        epilog="example: biglide simulate --controller smc-bs --trajectory T2 --dm 0.3 --plot t2.png",
    )
    sp.add_argument("--controller", default="smc-bs", choices=list(CONTROLLERS), metavar="NAME",
                    help=f"one of {', '.join(CONTROLLERS)} (default smc-bs)")
    sp.add_argument("--trajectory", metavar="T", help=f"{'|'.join(PAPER_TRAJECTORIES)} (default T1)")
    sp.add_argument("--from", dest="start_pose", type=_pair, metavar="X,Y", help="start pose of a quintic move")
    sp.add_argument("--to", dest="end_pose", type=_pair, metavar="X,Y", help="end pose of a quintic move")
    sp.add_argument("--move-time", type=_number, default=1.0, metavar="S", help="move duration (default 1)")
    sp.add_argument("--horizon", type=_number, default=2.0, metavar="S", help="criteria horizon (default 2)")
    sp.add_argument("--dm", type=_number, default=0.0, metavar="KG", help="payload (default 0)")
    sp.add_argument("--plant", default="elastic", choices=list(PLANTS), help="default elastic")
    sp.add_argument("--measure", default="link", choices=list(MEASUREMENTS),
                    help="what the controller sees: link side P (default) or motor encoders")
    sp.add_argument("--friction", default="smooth", choices=list(FRICTIONS),
                    help="Stribeck friction variant on the elastic plant (default smooth)")
    sp.add_argument("--omega", type=_number, default=DEFAULT_OMEGA, metavar="RAD_S",
                    help=f"pole-placement bandwidth (default {DEFAULT_OMEGA:g}; at most omega_r/2)")
    sp.add_argument("--allow-fast", action="store_true", help="allow omega above omega_r/2")
    sp.add_argument("--gains", metavar="JSON",
                    help="gain overrides as a JSON object or a .json file; keys: pid-*: gp, gd, gi; "
                         "ctc: kp, kd, ki; smc: lam, k, eta, eps; smc-bs: k, beta, gamma, eps "
                         "(a number for both axes or [x, y])")
    sp.add_argument("--sign", default="tanh", choices=list(SIGN_MODES), help="sgn(S) evaluation (default tanh)")
    sp.add_argument("--sample-rate", type=_number, metavar="HZ",
                    help="sampled controller with zero-order hold (default: continuous)")
    sp.add_argument("--start", default="equilibrium", choices=list(STARTS),
                    help="equilibrium: closed loop at rest holding the start pose (default); "
                         "rest: plant's own rest, controller states zero")
    sp.add_argument("--solver", choices=list(SOLVERS), help="integrator (default tsit5, rk4 with --dt)")
    sp.add_argument("--rtol", type=_number, default=1e-7, help="adaptive relative tolerance (default 1e-7)")
    sp.add_argument("--atol", type=_number, default=1e-10, help="adaptive absolute tolerance (default 1e-10)")
    sp.add_argument("--dt", type=_number, help="fixed step (s) instead of adaptive steps")
    sp.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    sp.add_argument("--plot", metavar="FILE.png", help="figure: x-y response, error and both forces")
    sp.add_argument("--save", metavar="FILE", help="time series (.csv, .parquet or .npz)")
    sp.set_defaults(func=cmd_simulate)

    sp = sub.add_parser(
        "eval", parents=[common], help="evaluate a table of gain sets over trajectories x payloads",
        description="Evaluate every row of a gain table (CSV or Parquet; one column per gain key, "
                    "'k' for both axes or 'k_x', 'k_y' per axis) on every trajectory and payload in "
                    "batched, chunked, vmapped calls. The whole file is validated first.",
        epilog="example: biglide eval --controller smc-bs --gains gains.csv --out results.csv",
    )
    sp.add_argument("--controller", required=True, choices=list(CONTROLLERS), metavar="NAME",
                    help=f"one of {', '.join(CONTROLLERS)}")
    sp.add_argument("--gains", required=True, metavar="FILE", help="gain table, .csv or .parquet")
    sp.add_argument("--trajectories", default="T1,T2,T3,T4", help="comma list (default T1,T2,T3,T4)")
    sp.add_argument("--dm", default="0,0.816", help="comma list of payloads in kg (default 0,0.816)")
    sp.add_argument("--plant", default="elastic", choices=list(PLANTS))
    sp.add_argument("--measure", default="link", choices=list(MEASUREMENTS))
    sp.add_argument("--sign", default="tanh", choices=list(SIGN_MODES))
    sp.add_argument("--lanes", type=int, default=64,
                    help="rollouts per device per vmapped call (default 64; results are identical for "
                         "any number of devices at the same --lanes)")
    sp.add_argument("--skip-invalid", action="store_true", help="evaluate the valid rows, mark the others")
    sp.add_argument("--no-progress", action="store_true")
    sp.add_argument("--out", required=True, metavar="FILE", help="results, .csv or .parquet")
    sp.set_defaults(func=cmd_eval)

    sp = sub.add_parser(
        "sweep", parents=[common], help="Monte Carlo robustness sweep over perturbed plants",
        description="Sample N perturbed plants (masses +-10%%, payload in [0, 0.816] kg, k_t +-20%%, "
                    "friction and damping +-30%%; see --config) and run the controller on each across "
                    "T1-T4. Deterministic given --seed; Ctrl-C keeps the finished chunks and rerunning "
                    "the same command resumes.",
        epilog="example: biglide sweep --controller smc-bs --samples 2000 --seed 1 --out results/sweep",
    )
    sp.add_argument("--controller", required=True, choices=list(CONTROLLERS), metavar="NAME")
    sp.add_argument("--gains", metavar="JSON", help="gain overrides, JSON object or .json file")
    sp.add_argument("--samples", type=int, required=True, metavar="N")
    sp.add_argument("--seed", type=int, default=0, metavar="S")
    sp.add_argument("--config", metavar="FILE", help="TOML/JSON overrides of the perturbation config")
    sp.add_argument("--chunk", type=int, help="samples per chunk file (default 256)")
    sp.add_argument("--sign", default="tanh", choices=list(SIGN_MODES))
    sp.add_argument("--no-progress", action="store_true")
    sp.add_argument("--json", action="store_true", help="last stdout line: the summary as JSON")
    sp.add_argument("--out", required=True, metavar="DIR")
    sp.set_defaults(func=cmd_sweep)

    sp = sub.add_parser(
        "reproduce", parents=[common], help="the paper's comparison, with figures and a report",
        description="Run the paper's study (5 controllers x T1-T4 x dm in {0, 0.816}) on the elastic "
                    "and rigid plants, a damping/measurement sensitivity study and the payload "
                    "capacity; write metrics.csv, figures and report.md.",
    )
    sp.add_argument("--out", default="results/reproduce", metavar="DIR", help="default results/reproduce")
    sp.add_argument("--capacity-iters", type=int, default=6, metavar="N",
                    help="trisection rounds of the payload-capacity search (default 6)")
    sp.add_argument("--tuned", metavar="DIR", default=None,
                    help="add tuned controllers to the comparison (as NAME-tuned): a directory "
                         "written by `biglide tune`, or a directory of them (e.g. results/tune); "
                         "for each plant the tunes made on that plant are preferred")
    sp.add_argument("--no-progress", action="store_true", help="no progress bar")
    sp.add_argument("--json", action="store_true", help="last stdout line: a JSON summary")
    sp.set_defaults(func=cmd_reproduce)

    from .._bench import add_parser as add_bench
    from ..tuning._tune import add_parser as add_tune

    add_tune(sub, parents=[common])
    add_bench(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    import biglide_jax as bj

    try:
        return args.func(args)
    except bj.BiglideError as err:
        print(f"biglide {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"biglide {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
