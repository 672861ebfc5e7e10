"""``biglide params``: every parameter with its unit, source and, for assumptions, why."""

from __future__ import annotations

import json

from ..model._params import PARAM_INFO, PARAM_NAMES
from ._args import add_json_option, load_params_arg


def add_parser(sub, parents):
    sp = sub.add_parser("params", parents=parents, help="list every parameter, its unit and source",
                        description="List the parameters (paper Table 1 and this project's assumptions, "
                                    "marked *), with units and the reason for each assumption.")
    add_json_option(sp, "print one JSON object {name: value} (usable as a --params file)")
    sp.set_defaults(func=cmd_params)
    return sp


def cmd_params(args) -> int:
    values = load_params_arg(args).as_dict()
    if args.json:
        print(json.dumps(values))
        return 0
    print(f"{'name':<9} {'value':>14}  {'unit':<7} {'source':<11} meaning")
    for name in PARAM_NAMES:
        info = PARAM_INFO[name]
        mark = "*" if info.source != "paper" else " "
        print(f"{name:<9} {values[name]:>14.8g}  {info.unit:<7} {info.source + mark:<11} {info.meaning}")
    print("\n* not given by the paper; why each value was chosen:")
    for name in PARAM_NAMES:
        info = PARAM_INFO[name]
        if info.source != "paper":
            print(f"  {name}: {info.reason}")
    return 0
