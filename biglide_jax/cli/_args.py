"""What the commands share: argument types, the ``--params`` parent parser, the option blocks
(plant, measurement, friction, payload, sign, solver, controller, gains, output) and the
``--gains`` JSON reader.

Every block is defined once here so that an option reads and validates the same way in
each command that takes it.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib

from .._errors import GainError
from ..controllers import CONTROLLERS, ELASTIC_CONTROLLERS, SIGN_MODES, controller_class
from ..io._json import jsonable
from ..io._plotting import FIGURE_FORMATS
from ..model._params import load_params, paper_params
from ..sim._closedloop import SOLVERS, STARTS
from ..sim._engine import DTYPES, ENGINES, Engine
from ..studies._simulate import FRICTIONS, MEASUREMENTS, PLANTS

EPILOG_POSE = "Negative numbers need '=': --pose=-0.02,0.04 (argparse reads '-0.02' as an option otherwise)."


# --------------------------------------------------------------------------- argument types
def pair(text: str) -> list[float]:
    """``X,Y``: two finite numbers (metres)."""
    try:
        parts = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not two numbers X,Y (metres)") from None
    if len(parts) != 2 or not all(math.isfinite(v) for v in parts):
        raise argparse.ArgumentTypeError(f"{text!r} is not two finite numbers X,Y (metres)")
    return parts


def number(text: str) -> float:
    """A finite number: argparse's ``float`` would accept ``nan`` and ``inf``."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} must be finite")
    return v


# --------------------------------------------------------------------------- shared helpers
def params_parent() -> argparse.ArgumentParser:
    """The parent parser of every command: ``--params FILE``."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--params", metavar="FILE",
                        help="TOML or JSON file of parameter overrides (name = value); see `biglide params`")
    return common


def load_params_arg(args):
    """The parameters of ``--params FILE``, or the built-in ones."""
    return load_params(args.params) if getattr(args, "params", None) else paper_params()


def gains_arg(text):
    """``--gains``: a JSON object, or a .json file holding one; ``None`` stays ``None``."""
    if text is None:
        return None
    path = pathlib.Path(text)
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


def json_line(obj) -> str:
    """One line of JSON, non-finite numbers as null, arrays as lists."""
    return json.dumps(jsonable(obj))


# --------------------------------------------------------------------------- option blocks
def add_controller_option(sp, names=tuple(CONTROLLERS), default: str | None = "smc-bs"):
    """``--controller NAME`` among ``names``; required when there is no default."""
    text = f"one of {', '.join(names)}" + (f" (default {default})" if default else "")
    new = [n for n in names if n in ELASTIC_CONTROLLERS]
    if new:
        text += (f"; {', '.join(new)}: elastic-aware laws beyond the paper, with a joint loop that "
                 "needs --measure both (without the motor encoders they run as their rigid slow part)")
    sp.add_argument("--controller", default=default, required=default is None, choices=list(names),
                    metavar="NAME", help=text)


def add_gains_json_option(sp):
    """``--gains JSON``: gain overrides, with each controller's keys in the help."""
    keys = "; ".join(f"{c}: {', '.join(controller_class(c).gains_type.KEYS)}" for c in CONTROLLERS)
    sp.add_argument("--gains", metavar="JSON",
                    help=f"gain overrides as a JSON object or a .json file; keys: {keys} "
                         "(a number for both axes or [x, y])")


def add_plant_options(sp, *, friction: bool = True):
    """``--plant``, ``--measure`` and (unless ``friction=False``) ``--friction``."""
    sp.add_argument("--plant", default="elastic", choices=list(PLANTS),
                    help="elastic: actuators joined to the links by spring-dampers (default); "
                         "rigid: the nominal model carrying the payload")
    sp.add_argument("--measure", default="link", choices=list(MEASUREMENTS),
                    help="what the controller sees on the elastic plant: link side P (default), "
                         "motor encoders (P_hat = DGM(q_a)), or both read together (the link side "
                         "as with link plus the motor encoders: what the elastic-aware laws "
                         "composite and cascade need for their joint loop)")
    if friction:
        sp.add_argument("--friction", default="smooth", choices=list(FRICTIONS),
                        help="Stribeck friction variant on the elastic plant (default smooth)")


def add_dm_option(sp, *, default: float | None = 0.0, help: str = "payload added to the platform"):
    """``--dm KG``: one payload (checked by the library: finite and >= 0)."""
    sp.add_argument("--dm", type=number, default=default, metavar="KG",
                    help=f"{help} (default {0.0 if default is None else default:g})")


def add_sign_option(sp):
    """``--sign``: how the sliding-mode laws evaluate sgn(S)."""
    sp.add_argument("--sign", default="tanh", choices=list(SIGN_MODES),
                    help="sgn(S) in the sliding-mode laws: exact sign, tanh(S/eps) or sat(S/eps) "
                         "(default tanh)")


def add_solver_options(sp):
    """``--start``, ``--solver``, ``--rtol``, ``--atol``, ``--dt``: how one rollout is integrated."""
    sp.add_argument("--start", default="equilibrium", choices=list(STARTS),
                    help="equilibrium: closed loop at rest holding the start pose (default); "
                         "rest: plant's own rest, controller states zero")
    sp.add_argument("--solver", choices=list(SOLVERS), help="integrator (default tsit5, rk4 with --dt)")
    sp.add_argument("--rtol", type=number, default=1e-7, help="adaptive relative tolerance (default 1e-7)")
    sp.add_argument("--atol", type=number, default=1e-10, help="adaptive absolute tolerance (default 1e-10)")
    sp.add_argument("--dt", type=number, help="fixed step (s) instead of adaptive steps")


def add_engine_options(sp, default: str = "fast", dt: float = Engine.dt):
    """``--engine``, ``--engine-dt``: the fast engine (fixed steps checked per member) or
    the adaptive path; ``dt`` the default base step."""
    sp.add_argument("--engine", default=default, choices=list(ENGINES),
                    help="fast: fixed Runge-Kutta steps, each run's criteria checked (within 1e-3, "
                         "the accuracy contract) against a run at 1.5 times the step, and re-run at "
                         "half the step, then on the adaptive path, when they miss; adaptive: every "
                         f"run on the adaptive path (default {default})")
    sp.add_argument("--engine-dt", type=number, default=dt, metavar="S",
                    help=f"the fast engine's base step (default {dt:g} s)")
    sp.add_argument("--dtype", default="float64", choices=list(DTYPES),
                    help="the fast engine's precision (default float64). float32: each run's "
                         "base-step integration in single precision, checked against the float64 "
                         "run at 1.5 times the step (so its rounding is checked too); a run that misses "
                         "the contract is run again in float64. Needs --engine fast")


def engine_arg(args) -> Engine:
    return Engine(kind=args.engine, dt=args.engine_dt, dtype=args.dtype)


def add_json_option(sp, help: str = "last stdout line: one JSON object"):
    sp.add_argument("--json", action="store_true", help=help)


def add_progress_option(sp):
    sp.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_format_option(sp):
    """``--format png|pdf|svg``: the format of the command's figures."""
    sp.add_argument("--format", dest="fig_format", choices=list(FIGURE_FORMATS),
                    help="figure format (default: the figure file's suffix, else png)")


def positive_int(text: str) -> int:
    """A whole number >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be at least 1")
    return v


def add_cluster_options(sp, unit: str = "chunk"):
    """``--scheduler ADDRESS`` or ``--workers N`` (one of them): run the ``unit``s on Dask."""
    group = sp.add_argument_group(
        "Dask cluster (optional; needs `pip install 'biglide-jax[dask]'`)",
        f"Without these options the command runs in this process. With one of them each {unit} "
        "is a task that a Dask worker computes; this process writes the results, identical byte "
        "for byte to an in-process run. A worker that dies has its task rerun elsewhere. "
        "See README.md, 'Scaling out'.")
    both = group.add_mutually_exclusive_group()
    both.add_argument("--scheduler", metavar="ADDRESS",
                      help="connect to a running Dask scheduler, e.g. tcp://10.0.0.5:8786, started "
                           "with `dask scheduler`, its workers with `dask worker ADDRESS --nworkers 1 "
                           "--nthreads 1` (one per machine or GPU)")
    both.add_argument("--workers", type=positive_int, metavar="N",
                      help="start a local cluster of N worker processes (one thread each) for this "
                           "run, and stop it at the end")


class ExamplesFormatter(argparse.HelpFormatter):
    """argparse's formatter, except that a text with line breaks (a list of examples) is
    printed as written instead of refilled into one paragraph."""

    def _fill_text(self, text, width, indent):
        if "\n" in text:
            return "\n".join(indent + line for line in text.splitlines())
        return super()._fill_text(text, width, indent)
