"""Study results as pandas DataFrames: one row per run, every column of a stated type."""

from __future__ import annotations

import pandas as pd

CRITERIA_TYPES = {"iae_x": "float64", "iae_y": "float64", "isv_1": "float64", "isv_2": "float64",
                  "stable": "bool", "failure": "str"}


def typed_frame(rows, types: dict, attrs: dict | None = None) -> pd.DataFrame:
    """``rows`` (dicts) as a DataFrame, the columns named in ``types`` first and of those
    types (present even when there is no row), the others after them as pandas infers
    them; ``attrs`` (the run's summary) in ``frame.attrs``."""
    frame = pd.DataFrame(list(rows))
    for col, dtype in types.items():
        frame[col] = (frame[col] if col in frame else pd.Series([], dtype=dtype)).astype(dtype)
    frame = frame[list(types) + [c for c in frame.columns if c not in types]]
    frame.attrs.update(attrs or {})
    return frame
