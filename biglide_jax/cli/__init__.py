"""The ``biglide`` command: a thin layer that parses, validates, calls the library, prints.

One module per command (``_params``, ``_modes``, ``_bode``, ``_simulate``, ``_animate``,
``_eval``, ``_sweep``, ``_reproduce``, ``_tune``), each with ``add_parser(sub, parents)`` and its ``cmd_*``
function; the argument types and the option blocks they share are in ``_args``.
Every library error (bad parameter, pose, gain, name) becomes a one-line message on
stderr and exit code 2; no traceback.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

import equinox._errors as _eqx_errors
import jax

# JAX has no public test of whether its backends have started (XLA_FLAGS is read then)
from jax._src.xla_bridge import backends_are_initialized as _jax_started

from .._errors import BiglideError
from ..sim._runner import cpu_xla_flags

from . import _animate, _bode, _eval, _modes, _params, _reproduce, _simulate, _sweep, _tune
from ._args import params_parent

COMMANDS = (_params, _modes, _bode, _simulate, _animate, _eval, _sweep, _reproduce, _tune)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="biglide",
        description="Differentiable simulator and gain tuner for the Biglide parallel robot "
                    "with elastic joints (see README.md).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    common = params_parent()
    for command in COMMANDS:
        command.add_parser(sub, [common])
    return parser


def use_all_cores():
    """Make each CPU core a JAX device (``cpu_xla_flags``) unless the user set ``XLA_FLAGS``
    or JAX has already started (in a Python session that computed before calling
    :func:`main`, the flags could no longer take effect)."""
    if "XLA_FLAGS" in os.environ or _jax_started():
        return
    os.environ["XLA_FLAGS"] = cpu_xla_flags()


CACHE_ENV = "BIGLIDE_COMPILATION_CACHE"
CACHE_OFF = ("off", "0", "no", "false")
MIN_COMPILE_TIME_ENV = "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"


def default_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "biglide-jax", "xla")


def use_compilation_cache():
    """Keep the compiled programs between runs: JAX's persistent compilation cache in
    ``$BIGLIDE_COMPILATION_CACHE`` (default :func:`default_cache_dir`; ``off`` turns it
    off), unless the user set JAX's own ``JAX_COMPILATION_CACHE_DIR``, which JAX reads.

    Most of a command's first run is XLA compiling its programs, once per device (a fresh
    ``biglide eval`` of 1,024 rows: 13 s, of which the rollouts take under 1 s). Every
    program is kept, the small ones too (JAX keeps only those that took a second to
    compile, unless ``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`` says otherwise): the
    host side's array operations are one small program each, 40-140 ms to compile and
    milliseconds to load, and a warm ``biglide tune`` compiled 131 of them again, 6 s of
    its time (BENCHMARKS.md, log row 74). A cached program is the executable the
    compiling run produced, so no result changes."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    setting = os.environ.get(CACHE_ENV, "").strip()
    if setting.lower() in CACHE_OFF:
        return
    jax.config.update("jax_compilation_cache_dir", setting or default_cache_dir())
    if MIN_COMPILE_TIME_ENV not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def skip_runtime_checks():
    """Leave out equinox's run-time checks of diffrax's arguments (``EQX_ON_ERROR=off``)
    unless the user set ``EQX_ON_ERROR``.

    Where an argument is traced (the sample times of a saved series, the start of a
    sampled control interval) diffrax checks it at run time by a host callback, and a
    program with a callback is kept neither in JAX's compilation cache nor in the
    traced-program store (``sim/_traced.py``): a warm ``biglide reproduce`` compiled and
    traced 14 such programs again (BENCHMARKS.md, log row 66). The command's arguments
    are valid by construction (increasing sample times within the horizon, intervals
    forward in time); a passed check returns its argument unchanged, so no number
    changes. The library itself leaves the setting to its user."""
    if "EQX_ON_ERROR" not in os.environ and hasattr(_eqx_errors, "EQX_ON_ERROR"):
        _eqx_errors.EQX_ON_ERROR = "off"


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    use_all_cores()
    use_compilation_cache()
    skip_runtime_checks()
    try:
        return args.func(args)
    except BiglideError as err:
        print(f"biglide {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"biglide {args.command}: interrupted", file=sys.stderr)
        return 130


def run():
    """The ``biglide`` executable: :func:`main`, then the process ends at once.

    When a command returns, every file it wrote is closed and its workers (threads, a
    Dask cluster) are stopped; what remains is the interpreter tearing down what JAX
    holds (its backends, every loaded executable) and the modules: 1.4-2 s of a default
    ``biglide tune`` (BENCHMARKS.md, log row 74), which this exit skips after flushing
    the output. :func:`main`, which tests and scripts call, returns as usual."""
    try:
        code = main()
        sys.stdout.flush()
        sys.stderr.flush()
    except BrokenPipeError:  # the reader has gone (``biglide params | head``): no traceback
        code = 1
    logging.shutdown()
    os._exit(code)


if __name__ == "__main__":
    run()
