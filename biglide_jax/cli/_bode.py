"""``biglide bode``: the plant's frequency response at a pose, a controller's loop transfer with
its margins, and the closed loop's bandwidth."""

from __future__ import annotations

from ..controllers import DEFAULT_OMEGA
from ..io._bode import bode_figure
from ..io._plotting import figure_path
from ..studies._bode import bode
from ._args import (
    EPILOG_POSE, add_controller_option, add_dm_option, add_format_option, add_gains_json_option,
    add_json_option, add_plant_options, add_sign_option, gains_arg, json_line, load_params_arg, number,
    pair,
)


def add_parser(sub, parents):
    sp = sub.add_parser(
        "bode", parents=parents, help="frequency responses: plant, loop transfer and margins, closed loop",
        description="Linearise the plant at a pose (automatic differentiation of the simulated field) "
                    "and a controller's loop there; print the plant's resonances and antiresonances, "
                    "the gain and phase margins of each actuator's loop and the closed loop's bandwidth, "
                    "and draw them. Friction is off unless --friction says otherwise. " + EPILOG_POSE,
        epilog="example: biglide bode --controller ctc --pose=-0.04,0.025 --plot bode.svg --json",
    )
    add_controller_option(sp)
    sp.add_argument("--pose", type=pair, metavar="X,Y", help="pose in metres (default: the reference pose)")
    add_dm_option(sp)
    add_plant_options(sp, friction=False)
    sp.add_argument("--friction", default="none", choices=["none", "smooth"],
                    help="friction of the elastic plant (default none: the smooth law's slope at rest "
                         "is an artefact of the smoothing)")
    sp.add_argument("--omega", type=number, default=DEFAULT_OMEGA, metavar="RAD_S",
                    help=f"pole-placement bandwidth (default {DEFAULT_OMEGA:g}; at most omega_r/2)")
    sp.add_argument("--allow-fast", action="store_true", help="allow omega above omega_r/2")
    add_gains_json_option(sp)
    add_sign_option(sp)
    sp.add_argument("--plot", metavar="FILE", help="figure: plant, loop transfer, closed loop")
    add_format_option(sp)
    add_json_option(sp)
    sp.set_defaults(func=cmd_bode)
    return sp


def _fmt(v, unit, digits=3):
    return "n/a" if v is None else f"{v:.{digits}g} {unit}"


def cmd_bode(args) -> int:
    p = load_params_arg(args)
    plot = figure_path(args.plot, args.fig_format) if args.plot else None
    res = bode(args.controller, params=p, pose=args.pose, dm=args.dm, plant=args.plant,
               measurement=args.measure, friction=args.friction, omega=args.omega,
               gains=gains_arg(args.gains), allow_fast=args.allow_fast, sign=args.sign)
    s = res.summary
    if plot:
        bode_figure(res, f"{args.controller} on the {args.plant} plant at ({s['pose'][0]:g}, "
                         f"{s['pose'][1]:g}) m, dm = {s['dm']:g} kg", plot)
    if args.json:
        print(json_line(dict(s, plot=str(plot) if plot else None)))
        return 0
    print(f"{args.controller} on the {args.plant} plant ({args.measure} measurement, friction "
          f"{args.friction}) at ({s['pose'][0]:g}, {s['pose'][1]:g}) m, dm = {s['dm']:g} kg; "
          f"omega_r = {s['omega_r']:g}, omega_r/2 = {s['omega_r'] / 2:g} rad/s")
    print("resonances: " + (", ".join(f"{r['omega']:.2f} rad/s (zeta {r['zeta']:.3f})"
                                       for r in s["resonances"]) or "none"))
    print("antiresonances (motor side): " + (", ".join(
        f"{z['channel']} {z['omega']:.2f} rad/s (zeta {z['zeta']:.3f})" for z in s["antiresonances"]) or "none"))
    for m, b in zip(s["margins"], s["bandwidth"]):
        print(f"actuator {m['actuator']}: gain margin {_fmt(m['gain_margin_db'], 'dB')} at "
              f"{_fmt(m['phase_crossover'], 'rad/s')}, phase margin {_fmt(m['phase_margin_deg'], 'deg')} "
              f"at {_fmt(m['gain_crossover'], 'rad/s')}; closed-loop bandwidth of {b['axis']} "
              f"{_fmt(b['bandwidth'], 'rad/s')}")
    print("closed loop: " + ("stable" if s["closed_loop_stable"] else
                             f"UNSTABLE (largest real part {s['max_real_pole']:+.3f} 1/s)"))
    if plot:
        print(f"wrote {plot}")
    return 0
