"""Small vector operations shared by the guidance, the bridge and the batch (pure numpy)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def clamp_norm(vec_ne: Array, max_norm: float) -> Array:
    """Each horizontal vector (..., 2) scaled down to at most ``max_norm``, its direction
    kept; shorter ones unchanged. ``hypot`` does not overflow or underflow on the way."""
    norm = np.hypot(vec_ne[..., 0], vec_ne[..., 1])[..., None]
    return np.asarray(vec_ne * np.minimum(1.0, max_norm / np.maximum(norm, 1e-300)))
