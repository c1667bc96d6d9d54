"""JSON encoding helpers of the API (NumPy values, non-finite floats in error echoes)."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["json_default", "json_safe"]


def json_safe(o: Any) -> Any:
    """Non-finite floats (a NaN the client sent) as strings, so the answer is valid JSON."""
    if isinstance(o, float) and not np.isfinite(o):
        return str(o)
    if isinstance(o, dict):
        return {k: json_safe(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [json_safe(v) for v in o]
    return o


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for NumPy arrays and scalars."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.floating | np.integer):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
