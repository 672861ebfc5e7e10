"""The parameter pytree of the Biglide, its defaults, and their validation.

Every number the paper gives comes from its Table 1 (with erratum 4 of
``shared/spec/MODEL.md`` applied to ``J1``); every number it does not give is an
*assumption* of this project, marked as such in :data:`PARAM_INFO` with its reason.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
from typing import Any, Mapping

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._errors import ParameterError

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib


class Params(eqx.Module):
    """Physical and numerical parameters (SI units). An immutable pytree of scalars.

    Every leaf may also be an array with a leading batch axis (a population of perturbed
    plants), which is how Monte Carlo sweeps vmap over them.
    """

    # Geometry and rigid dynamics (paper Table 1).
    a: Any = 0.07
    m: Any = 0.034
    m1: Any = 0.8040
    m2: Any = 0.7940
    ms1: Any = 0.0045
    ms2: Any = 0.0043
    J1: Any = 2.22643e-4
    J2: Any = 2.539e-4
    g: Any = 9.81
    dm_paper: Any = 0.816
    # Elastic joints and actuators (assumptions, see PARAM_INFO).
    m_a: Any = 0.4
    b: Any = 0.2
    k_t: Any = 191.50924452088174
    b_t: Any = 3.7295645206154235
    Gfs: Any = 0.3
    Gfc: Any = 0.2
    vs: Any = 0.01
    v_eps: Any = 1e-3
    # Workspace and limits (assumptions).
    y_min: Any = 0.002
    y_margin: Any = 0.002
    x_max: Any = 0.08
    stroke: Any = 0.2
    # Calibration targets (from the paper's text, and the project's reference pose).
    omega_r: Any = 29.0
    zeta_t: Any = 0.3
    x_ref: Any = 0.0
    y_ref: Any = 0.04

    @property
    def lam1(self):
        return self.ms1 / self.a

    @property
    def lam2(self):
        return self.ms2 / self.a

    def replace(self, **changes) -> "Params":
        """A copy with some fields changed (no validation: call :func:`validate`)."""
        unknown = sorted(set(changes) - set(PARAM_NAMES))
        if unknown:
            raise ParameterError(
                f"unknown parameter(s) {unknown}; allowed: {', '.join(PARAM_NAMES)}"
            )
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, float]:
        return {name: float(getattr(self, name)) for name in PARAM_NAMES}


PARAM_NAMES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Params))


@dataclasses.dataclass(frozen=True)
class ParamInfo:
    unit: str
    meaning: str
    source: str  # "paper" or "assumption" or "calibrated"
    reason: str = ""


PARAM_INFO: dict[str, ParamInfo] = {
    "a": ParamInfo("m", "strut length", "assumption",
                   "the paper's only length is the high singularity y = 0.07, where y = a; "
                   "consistent with the struts' J/ms ratio"),
    "m": ParamInfo("kg", "platform (end-effector) mass", "paper"),
    "m1": ParamInfo("kg", "mass moving with cart 1 (cart, actuator, strut)", "paper"),
    "m2": ParamInfo("kg", "mass moving with cart 2", "paper"),
    "ms1": ParamInfo("kg m", "first moment of strut 1 about its cart pivot", "paper"),
    "ms2": ParamInfo("kg m", "first moment of strut 2 about its cart pivot", "paper"),
    "J1": ParamInfo("kg m^2", "second moment of strut 1 about its cart pivot", "assumption",
                    "Table 1 prints 222.643e-4, impossible for a 0.07 m strut (erratum 4); "
                    "2.22643e-4 is consistent with J2"),
    "J2": ParamInfo("kg m^2", "second moment of strut 2 about its cart pivot", "paper"),
    "g": ParamInfo("m/s^2", "gravity, along -y", "paper"),
    "dm_paper": ParamInfo("kg", "the paper's payload variation added to the platform", "paper"),
    "m_a": ParamInfo("kg", "actuator (motor side) mass of each cart", "assumption",
                     "not in the paper; half the cart mass, the prototype's value; "
                     "the linkage side keeps m_i - m_a"),
    "b": ParamInfo("N s/m", "viscous friction of each actuator", "assumption",
                   "not in the paper; small against the control's damping"),
    "k_t": ParamInfo("N/m", "elastic joint stiffness", "calibrated",
                     "set so that the lower elastic mode is omega_r at (x_ref, y_ref), dm = 0 "
                     "(biglide_jax.calibrate_stiffness)"),
    "b_t": ParamInfo("N s/m", "elastic joint damping", "calibrated",
                     "set so that the lower elastic mode has damping ratio zeta_t at the "
                     "reference pose (biglide_jax.calibrate_damping)"),
    "Gfs": ParamInfo("N", "static (breakaway) friction force", "assumption",
                     "not in the paper; a few percent of the gravity load"),
    "Gfc": ParamInfo("N", "Coulomb friction force", "assumption",
                     "not in the paper; below Gfs as Stribeck requires"),
    "vs": ParamInfo("m/s", "Stribeck velocity", "assumption", "not in the paper; 1 cm/s"),
    "v_eps": ParamInfo("m/s", "width of tanh in the smooth friction", "assumption",
                       "well below vs, so the Stribeck curve is kept"),
    "y_min": ParamInfo("m", "failure when y <= y_min (low singularity margin)", "assumption",
                       "MODEL.md default"),
    "y_margin": ParamInfo("m", "failure when y >= a - y_margin (high singularity margin)",
                          "assumption", "MODEL.md default"),
    "x_max": ParamInfo("m", "half-width in x of the workspace a reference may use", "assumption",
                       "T1-T4 use |x| <= 0.04; twice that keeps the carts well inside the stroke"),
    "stroke": ParamInfo("m", "failure when an actuator leaves |q_a| <= stroke", "assumption",
                        "MODEL.md default"),
    "omega_r": ParamInfo("rad/s", "lower resonance the stiffness is calibrated to", "paper",
                         "section 4.1"),
    "zeta_t": ParamInfo("1", "damping ratio of the lower elastic mode, sets b_t", "assumption",
                        "MODEL.md: 0.3 at the reference pose (0.1 and 0.6 are studied)"),
    "x_ref": ParamInfo("m", "x of the calibration reference pose", "assumption", "MODEL.md"),
    "y_ref": ParamInfo("m", "y of the calibration reference pose", "assumption", "MODEL.md"),
}

assert set(PARAM_INFO) == set(PARAM_NAMES)


def paper_params() -> Params:
    """The built-in parameters: the paper's Table 1 and this project's assumptions."""
    return Params()


def _scalar_ok(name: str, value: Any) -> float:
    if isinstance(value, (str, bytes, bool)):  # a quoted "0.05" or a true is a typo, not a number
        raise ParameterError(f"parameter {name} = {value!r} is not a number")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"parameter {name} = {value!r} is not a number") from None
    if not math.isfinite(v):
        raise ParameterError(f"parameter {name} = {v} must be finite")
    return v


def validate(params: Params) -> Params:
    """Check every physical rule; raise :class:`ParameterError` naming the value and rule.

    Works on scalar parameters and on batched ones (every member is checked).
    """
    vals = {}
    for name in PARAM_NAMES:
        arr = np.asarray(getattr(params, name), dtype=float)
        if not np.all(np.isfinite(arr)):
            raise ParameterError(f"parameter {name} = {arr.tolist()} must be finite")
        vals[name] = arr

    def bad(name, rule, mask=None):
        v = vals[name]
        shown = v if mask is None else v[mask] if v.shape else v
        shown = float(np.ravel(shown)[0])
        raise ParameterError(f"parameter {name} = {shown:g} is invalid: {rule}")

    for name in ("a", "m", "m1", "m2", "m_a", "g", "J1", "J2", "ms1", "ms2",
                 "k_t", "omega_r", "vs", "v_eps", "stroke", "x_max", "y_min", "y_margin"):
        if np.any(vals[name] <= 0):
            bad(name, "must be > 0", vals[name] <= 0)
    for name in ("b", "b_t", "Gfs", "Gfc", "dm_paper", "zeta_t"):
        if np.any(vals[name] < 0):
            bad(name, "must be >= 0", vals[name] < 0)
    for i in (1, 2):
        mi = f"m{i}"
        mask = vals["m_a"] >= vals[mi]
        if np.any(mask):
            bad("m_a", f"must be < {mi} = {float(np.ravel(vals[mi])[0]):g} "
                       f"(the linkage keeps {mi} - m_a > 0)", mask)
    mask = vals["Gfc"] > vals["Gfs"]
    if np.any(mask):
        bad("Gfc", f"must be <= Gfs = {float(np.ravel(vals['Gfs'])[0]):g} (Stribeck)", mask)
    mask = vals["y_min"] + vals["y_margin"] >= vals["a"]
    if np.any(mask):
        bad("y_min", "y_min + y_margin must be < a (the workspace would be empty)", mask)
    need = vals["x_max"] + vals["a"]
    mask = vals["stroke"] < need * (1.0 - 1e-12)  # equal is allowed, up to rounding
    if np.any(mask):
        bad("stroke", f"must be >= x_max + a = {float(np.ravel(need)[0]):g} m so the "
                      "stroke contains the workspace", mask)
    mask = (vals["y_ref"] <= vals["y_min"]) | (vals["y_ref"] >= vals["a"] - vals["y_margin"])
    if np.any(mask):
        bad("y_ref", "the reference pose must lie inside the workspace", mask)
    return params


def params_from_mapping(data: Mapping[str, Any], base: Params | None = None,
                        source: str = "overrides") -> Params:
    """Apply overrides (a mapping of MODEL.md names to numbers) to ``base`` and validate.

    Unknown keys are refused, as are non-numbers. ``k_t`` and ``b_t`` keep their values
    unless given: call :func:`biglide_jax.calibrate` to recompute them for new masses.
    """
    base = paper_params() if base is None else base
    if not isinstance(data, Mapping):
        raise ParameterError(f"{source}: expected a table of name = value, got {type(data).__name__}")
    if "params" in data and isinstance(data["params"], Mapping) and len(data) == 1:
        data = data["params"]
    unknown = sorted(set(data) - set(PARAM_NAMES))
    if unknown:
        raise ParameterError(
            f"{source}: unknown parameter(s) {', '.join(unknown)}; allowed: {', '.join(PARAM_NAMES)}"
        )
    changes = {k: _scalar_ok(k, v) for k, v in data.items()}
    return validate(base.replace(**changes))


def load_params(path: str | pathlib.Path, base: Params | None = None) -> Params:
    """Read overrides from a TOML or JSON file (flat ``name = value``, or a ``[params]`` table)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ParameterError(f"parameter file {str(path)!r} does not exist")
    text = path.read_text()
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        elif path.suffix.lower() == ".toml":
            data = tomllib.loads(text)
        else:
            raise ParameterError(
                f"parameter file {str(path)!r}: unknown format {path.suffix!r}; allowed: .toml, .json"
            )
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as err:
        raise ParameterError(f"parameter file {str(path)!r} is malformed: {err}") from None
    return params_from_mapping(data, base, source=f"parameter file {str(path)!r}")


def as_jnp(params: Params) -> Params:
    """The same parameters with every leaf a float64 (or default float) jax array."""
    return Params(**{n: jnp.asarray(getattr(params, n), dtype=float) for n in PARAM_NAMES})
