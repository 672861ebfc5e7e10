"""The plants by name, as the studies and the command line choose them."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import numpy as np

from .._errors import ConfigError, ParameterError
from ._elastic import MEASUREMENTS, ElasticPlant
from ._friction import FRICTION_LAWS
from ._rigid import RigidPlant

PLANTS = {"elastic": ElasticPlant, "rigid": RigidPlant}
FRICTIONS = tuple(FRICTION_LAWS)


def check_payload(dm) -> float:
    """``dm`` as a float, refused unless finite and >= 0 (kg)."""
    try:
        dm = float(dm)
    except (TypeError, ValueError):
        raise ParameterError(f"payload dm = {dm!r} is not a number") from None
    if not math.isfinite(dm) or dm < 0:
        raise ParameterError(f"payload dm = {dm} kg is invalid: must be finite and >= 0")
    return dm


def make_plant(params, kind: str = "elastic", dm: float = 0.0, *, measurement: str = "link",
               friction: str = "smooth"):
    """The ``elastic`` (default) or ``rigid`` plant carrying payload ``dm``.

    The rigid plant has ideal sensing and no friction: ``measurement`` and ``friction``
    apply to the elastic plant only."""
    dm = check_payload(dm)
    if kind == "elastic":
        return ElasticPlant(params, dm, friction=friction, measurement=measurement)
    if kind == "rigid":
        return RigidPlant(params, dm)
    raise ConfigError(f"unknown plant {kind!r}; allowed: {', '.join(PLANTS)}")


def make_plants(params, kind: str = "elastic", dms=(0.0,), *, measurement: str = "link",
                friction: str = "smooth"):
    """The plants :func:`make_plant` gives at each payload of ``dms``, stacked along a
    leading axis, as NumPy arrays.

    A plant depends on its payload through its ``dm`` leaf alone (the terms that follow
    from it are computed in the rollout), so one plant broadcast to the batch with the
    payloads put in equals the stacked plants leaf for leaf; built on the host, it
    costs no device operation per member (a capacity search of 64 payloads a round spent
    1.7 s of 4.6 s stacking plants op by op; BENCHMARKS.md, log row 74)."""
    dms = np.array([check_payload(d) for d in np.ravel(np.asarray(dms, dtype=object))], dtype=float)
    base = make_plant(params, kind, 0.0, measurement=measurement, friction=friction)
    n = dms.shape[0]
    batch = jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (n,) + np.shape(x)), base)
    return eqx.tree_at(lambda p: p.dm, batch, dms)
