"""Tuned gains in the studies: reading ``biglide tune`` directories, and the targets a tune
is judged by (tuned against baseline criteria and payload capacity).

Both live below the tuner so that ``biglide reproduce --tuned`` and the tuner's own report
share them without the studies importing the tuner.
"""

from __future__ import annotations

import json
import pathlib

from .._errors import ConfigError
from ..controllers import controller_class


def tuned_gains_from_dir(path, plant: str | None = None, *, as_dict: bool = False,
                         with_source: bool = False) -> dict:
    """``{controller: gains}`` from a tune directory or a directory of tune directories.

    A tune directory holds ``gains.json`` and ``result.json`` (the controller, the plant it
    was tuned on, whether ``--strict``). When several directories tune the same controller
    the one tuned on ``plant`` (if given) wins, then a default (non-strict) tune over a
    strict one, then the first by path. ``as_dict`` returns the ``{key: [x, y]}`` mappings
    instead of gain pytrees; ``with_source`` makes each value a pair ``(gains, source)``
    with ``source = dict(dir, plant, strict)`` of the tune chosen. For ``biglide reproduce
    --tuned DIR`` call it once per plant.
    """
    root = pathlib.Path(path)
    if not root.is_dir():
        raise ConfigError(f"tuned-gains directory {str(root)!r} does not exist")
    dirs = [root] if (root / "gains.json").is_file() else sorted(
        p.parent for p in root.glob("*/gains.json"))
    if not dirs:
        raise ConfigError(f"no gains.json in {str(root)!r} or its subdirectories")
    candidates: dict = {}
    for d in dirs:
        meta_path = d / "result.json"
        if not meta_path.is_file():
            raise ConfigError(f"{d}/gains.json has no result.json beside it (which controller?)")
        try:
            meta = json.loads(meta_path.read_text())
            data = json.loads((d / "gains.json").read_text())
            name = meta["controller"]
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise ConfigError(f"malformed tune directory {str(d)!r}: {e}") from None
        rank = (0 if plant is None or meta.get("plant") == plant else 1, bool(meta.get("strict")), str(d))
        source = dict(dir=str(d), plant=meta.get("plant"), strict=bool(meta.get("strict")))
        candidates.setdefault(name, []).append((rank, data, source))
    out = {}
    for name, cands in candidates.items():
        _, data, source = min(cands, key=lambda c: c[0])
        g = data if as_dict else controller_class(name).gains_type.from_mapping(
            data, source=f"{source['dir']}/gains.json")
        out[name] = (g, source) if with_source else g
    return out


def targets(base_rows, tuned_rows, cap_base, cap_tuned) -> dict:
    """The tuning targets, over the scenarios where the baseline is stable.

    Met when the tuned gains are stable wherever the baseline is, their summed IAE is at
    most a third of the baseline's and their summed ISV at most 1.5 times it, and their
    payload capacity is at least the baseline's. ``base_rows`` and ``tuned_rows`` are
    criteria rows of the same scenarios in the same order.
    """
    sel = [i for i, r in enumerate(base_rows) if r["stable"]]
    stable_ok = all(tuned_rows[i]["stable"] for i in sel)
    out = dict(baseline_stable=len(sel), tuned_stable=sum(r["stable"] for r in tuned_rows),
               n=len(base_rows), stable_where_baseline_stable=stable_ok)
    if sel and stable_ok:
        iae_b = sum(base_rows[i]["iae_x"] + base_rows[i]["iae_y"] for i in sel)
        iae_t = sum(tuned_rows[i]["iae_x"] + tuned_rows[i]["iae_y"] for i in sel)
        isv_b = sum(base_rows[i]["isv_1"] + base_rows[i]["isv_2"] for i in sel)
        isv_t = sum(tuned_rows[i]["isv_1"] + tuned_rows[i]["isv_2"] for i in sel)
        out.update(iae_ratio=iae_t / iae_b, isv_ratio=isv_t / isv_b,
                   iae_met=iae_t <= iae_b / 3, isv_met=isv_t <= 1.5 * isv_b)
    elif not sel:
        out.update(iae_ratio=None, isv_ratio=None, iae_met=None, isv_met=None,
                   note="the baseline is stable in no scenario: the IAE/ISV targets are vacuous")
    else:
        out.update(iae_ratio=None, isv_ratio=None, iae_met=False, isv_met=False)
    out.update(capacity_baseline=cap_base, capacity_tuned=cap_tuned,
               capacity_met=(cap_tuned is None or cap_base is None) or cap_tuned >= cap_base - 1e-12)
    return out
