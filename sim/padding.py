"""Fixed shapes for jit-compiled batches: :func:`pad_rows` pads a batch to a bucket size with copies of a real row.

A padded row repeats row 0, so it is a valid input (a real vertex, face, pose or grasp) that every consumer can
evaluate without NaNs; callers drop or mask the padding rows afterwards.
"""

from __future__ import annotations

import numpy as np


def pad_rows(a, n: int, dtype=None) -> np.ndarray:
    """``a`` (m, ...) with row 0 repeated up to ``n`` rows (unchanged when m >= n); ``dtype`` converts first.
    ValueError for an empty ``a`` that needs padding (no row to repeat)."""
    a = np.asarray(a, dtype)
    if len(a) >= n:
        return a
    if len(a) == 0:
        raise ValueError(f"cannot pad an empty array to {n} rows: there is no row to repeat")
    return np.concatenate([a, np.repeat(a[:1], n - len(a), axis=0)], axis=0)
