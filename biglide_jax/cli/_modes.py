"""``biglide modes``: the elastic plant's modes at a pose, optionally mapped over the workspace."""

from __future__ import annotations

import numpy as np

from ..io._plotting import figure_path, new_figure, save_figure
from ..plants._modes import lower_mode_damping_ratio, mode_map, modes
from ._args import (
    EPILOG_POSE, add_dm_option, add_format_option, add_json_option, json_line, load_params_arg, pair,
)

MAP_X = np.linspace(-0.04, 0.04, 5)
MAP_Y = np.array([0.015, 0.02, 0.025, 0.03, 0.04, 0.05, 0.06, 0.065])


def add_parser(sub, parents):
    sp = sub.add_parser("modes", parents=parents, help="elastic modal frequencies at a pose",
                        description="Linearise the elastic plant at rest (actuator forces held) and print "
                                    "its two elastic modes. " + EPILOG_POSE)
    sp.add_argument("--pose", type=pair, metavar="X,Y", help="pose in metres (default: the reference pose)")
    add_dm_option(sp, default=None)
    sp.add_argument("--map", action="store_true", help="also print the lower mode over y and payload")
    sp.add_argument("--map-plot", metavar="FILE", help="write a figure of the modes over y and payload")
    add_format_option(sp)
    add_json_option(sp)
    sp.set_defaults(func=cmd_modes)
    return sp


def _map_figure(p, grid, dms, path):
    fig = new_figure(figsize=(7, 4.5))
    ax = fig.subplots()
    for k, d in enumerate(dms):
        ax.plot(MAP_Y * 1e3, grid[k, :, 2, 0], "o-", label=f"lower, dm = {d:g} kg")
        ax.plot(MAP_Y * 1e3, grid[k, :, 2, 1], "x--", color=f"C{k}", alpha=0.6)
    ax.axhline(float(p.omega_r), color="k", lw=0.8, ls=":")
    ax.set(xlabel="y (mm), x = 0", ylabel="elastic modes (rad/s)",
           title="elastic modes over the workspace (solid: lower, dashed: upper)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)


def cmd_modes(args) -> int:
    p = load_params_arg(args)
    pose = args.pose if args.pose is not None else [float(p.x_ref), float(p.y_ref)]
    m = modes(p, pose, args.dm if args.dm is not None else 0.0)
    map_plot = figure_path(args.map_plot, args.fig_format) if args.map_plot else None
    if args.map or map_plot:
        dms = [0.0, 0.2, 0.4, float(p.dm_paper)]
        grid = mode_map(p, MAP_X, MAP_Y, dms)
        if not args.json:
            print("lower elastic mode (rad/s) over y (rows) and payload (columns), at x = 0:")
            print("   y (m) " + "".join(f"  dm={d:<6g}" for d in dms))
            for j, y in enumerate(MAP_Y):
                print(f"  {y:6.3f} " + "".join(f"  {grid[k, j, 2, 0]:9.2f}" for k in range(len(dms))))
            spread = grid[0, :, :, 0]
            print(f"over x in [-0.04, 0.04] at dm = 0 the lower mode varies by at most "
                  f"{np.max(spread.max(axis=1) - spread.min(axis=1)):.3g} rad/s at fixed y")
        if map_plot:
            _map_figure(p, grid, dms, map_plot)
            print(f"wrote {map_plot}")
    out = dict(modes_rad_s=m.elastic_rad_s.tolist(), omega_sq=m.omega_sq.tolist(),
               k_t=float(p.k_t), b_t=float(p.b_t), pose=m.pose.tolist(), dm=m.dm,
               damping_ratio_lower=lower_mode_damping_ratio(p, m.pose, m.dm))
    if args.json:
        print(json_line(out))
    else:
        print(f"pose ({m.pose[0]:g}, {m.pose[1]:g}) m, payload dm = {m.dm:g} kg, k_t = {float(p.k_t):.6g} N/m")
        print(f"elastic modes: {m.elastic_rad_s[0]:.4f} and {m.elastic_rad_s[1]:.4f} rad/s "
              f"(lower-mode damping ratio {out['damping_ratio_lower']:.3f})")
        print(f"rigid-body eigenvalues omega^2: {m.omega_sq[0]:.4g}, {m.omega_sq[1]:.4g} rad^2/s^2 "
              "(x translation; y under constant forces, negative: not held)")
    return 0
