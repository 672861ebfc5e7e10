"""``biglide simulate``: one closed-loop simulation, its criteria, and optionally a figure and
the time series."""

from __future__ import annotations

import pathlib

import numpy as np
import pandas as pd

from .._errors import ConfigError
from ..controllers import DEFAULT_OMEGA
from ..io._plotting import figure_path, simulation_figure
from ..sim._closedloop import SolverConfig
from ..studies._simulate import make_trajectory, simulate
from ..trajectories._trajectories import PAPER_TRAJECTORIES
from ._args import (
    EPILOG_POSE, add_controller_option, add_dm_option, add_format_option, add_gains_json_option,
    add_engine_options, add_json_option, add_plant_options, engine_arg, add_sign_option, add_solver_options, gains_arg, json_line,
    load_params_arg, number, pair,
)


def add_parser(sub, parents):
    sp = sub.add_parser(
        "simulate", parents=parents, help="one closed-loop simulation and its IAE/ISV criteria",
        description="Simulate one controller on one reference and print IAE and ISV. "
                    "A run that leaves the workspace or its stroke reports stable: false and why. "
                    + EPILOG_POSE,
        epilog="example: biglide simulate --controller smc-bs --trajectory T2 --dm 0.3 --plot t2.png",
    )
    add_simulation_options(sp)
    add_json_option(sp)
    sp.add_argument("--plot", metavar="FILE", help="figure: x-y response, error and both forces")
    add_format_option(sp)
    sp.add_argument("--save", metavar="FILE", help="time series, .csv, .parquet or .npz by the suffix")
    sp.set_defaults(func=cmd_simulate)
    return sp


def add_simulation_options(sp):
    """The options that say which simulation runs (also ``biglide animate``'s)."""
    add_controller_option(sp)
    sp.add_argument("--trajectory", metavar="T", help=f"{'|'.join(PAPER_TRAJECTORIES)} (default T1)")
    sp.add_argument("--from", dest="start_pose", type=pair, metavar="X,Y", help="start pose of a quintic move")
    sp.add_argument("--to", dest="end_pose", type=pair, metavar="X,Y", help="end pose of a quintic move")
    sp.add_argument("--move-time", type=number, default=1.0, metavar="S", help="move duration (default 1)")
    sp.add_argument("--horizon", type=number, default=2.0, metavar="S", help="criteria horizon (default 2)")
    add_dm_option(sp)
    add_plant_options(sp)
    sp.add_argument("--omega", type=number, default=DEFAULT_OMEGA, metavar="RAD_S",
                    help=f"pole-placement bandwidth (default {DEFAULT_OMEGA:g}; at most omega_r/2)")
    sp.add_argument("--allow-fast", action="store_true", help="allow omega above omega_r/2")
    add_gains_json_option(sp)
    add_sign_option(sp)
    sp.add_argument("--sample-rate", type=number, metavar="HZ",
                    help="sampled controller with zero-order hold (default: continuous)")
    add_solver_options(sp)
    add_engine_options(sp)


def run_from_args(args, n_save: int):
    """The simulation the options of :func:`add_simulation_options` ask for, and its
    trajectory's name."""
    p = load_params_arg(args)
    if args.trajectory is None and args.start_pose is None and args.end_pose is None:
        args.trajectory = "T1"
    traj = make_trajectory(p, args.trajectory, start=args.start_pose, end=args.end_pose,
                           move_time=args.move_time, horizon=args.horizon)
    solver = SolverConfig(rtol=args.rtol, atol=args.atol, dt=args.dt,
                          solver=args.solver or ("rk4" if args.dt else "tsit5"))
    res = simulate(args.controller, traj, params=p, plant=args.plant, dm=args.dm,
                   measurement=args.measure, friction=args.friction, omega=args.omega,
                   gains=gains_arg(args.gains), sign=args.sign, sample_rate=args.sample_rate,
                   start=args.start, solver=solver, n_save=n_save, allow_fast=args.allow_fast,
                   engine=engine_arg(args))
    name = args.trajectory or f"({traj.P0[0]:g},{traj.P0[1]:g})->({traj.P1[0]:g},{traj.P1[1]:g})"
    return res, name


def cmd_simulate(args) -> int:
    # checked before the run: a bad suffix would otherwise fail after it
    plot = figure_path(args.plot, args.fig_format) if args.plot else None
    if args.save:
        _check_series_path(args.save)
    res, name = run_from_args(args, 401 if (plot or args.save) else 0)
    crit = res.criteria()
    if plot:
        simulation_figure(res, f"{args.controller}, {args.plant} plant, {name}, dm = {args.dm:g} kg", plot)
    if args.save:
        save_series(res, args.save)
    if not args.json:
        print(f"{args.controller} on the {args.plant} plant ({args.measure} measurement), {name}, "
              f"dm = {args.dm:g} kg, start = {args.start}")
        print("gains: " + ", ".join(f"{k} = {np.round(v, 6).tolist()}" for k, v in res.gains.items()))
        if res.stable:
            print(f"IAE x = {crit['iae_x']:.6g} m s, IAE y = {crit['iae_y']:.6g} m s, "
                  f"ISV 1 = {crit['isv_1']:.6g} N^2 s, ISV 2 = {crit['isv_2']:.6g} N^2 s")
        else:
            print(f"UNSTABLE: {crit['failure_text']} at t = {res.t_end:.5f} s")
        print(f"criteria from: {res.engine}")
        for f in (plot, args.save):
            if f:
                print(f"wrote {f}")
    out = dict(controller=args.controller, trajectory=name, plant=args.plant, measure=args.measure,
               dm=args.dm, start=args.start, **crit, gains=res.gains,
               poles=[[complex(z) for z in row] for row in res.poles])
    if args.json:
        print(json_line(out))
    return 0


SERIES_FORMATS = (".csv", ".parquet", ".npz")


def _check_series_path(path) -> pathlib.Path:
    path = pathlib.Path(path)
    if path.suffix.lower() not in SERIES_FORMATS:
        raise ConfigError(f"--save {str(path)!r}: unknown format {path.suffix!r}; allowed: "
                          + ", ".join(SERIES_FORMATS))
    return path


def save_series(res, path):
    """The saved samples of ``res`` (t, x, y, x_ref, y_ref, Gamma_1, Gamma_2) as CSV, Parquet
    or .npz, by the suffix of ``path``."""
    path = _check_series_path(path)
    ok = np.isfinite(res.ts)
    cols = {"t": res.ts[ok], "x": res.P[ok, 0], "y": res.P[ok, 1], "x_ref": res.P_ref[ok, 0],
            "y_ref": res.P_ref[ok, 1], "Gamma_1": res.force[ok, 0], "Gamma_2": res.force[ok, 1]}
    if path.suffix.lower() == ".npz":
        np.savez(path, **cols)
    elif path.suffix.lower() == ".parquet":
        pd.DataFrame(cols).to_parquet(path)
    else:
        pd.DataFrame(cols).to_csv(path, index=False)
