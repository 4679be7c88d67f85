"""clamp_norm (bridge/guidance/vectors.py): the saturation the baselines, the drift
observer, the batch and the tracker share."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bridge.guidance.vectors import clamp_norm

finite = st.floats(-1e150, 1e150, allow_nan=False)


@given(arrays(np.float64, st.tuples(st.integers(1, 4), st.just(2)), elements=finite),
       st.floats(1e-3, 1e3))  # fmt: skip
def test_long_vectors_are_cut_to_the_limit_along_their_direction(v: np.ndarray, cap: float) -> None:
    out = clamp_norm(v, cap)
    norm_in, norm_out = np.hypot(v[:, 0], v[:, 1]), np.hypot(out[:, 0], out[:, 1])
    assert np.all(norm_out <= cap * (1 + 1e-12))
    short = norm_in <= cap
    assert np.array_equal(out[short], v[short])
    long = ~short
    # same direction: the cross product vanishes and the dot product is positive
    cross = v[long, 0] * out[long, 1] - v[long, 1] * out[long, 0]
    assert np.all(np.abs(cross) <= 1e-9 * norm_in[long] * cap)
    assert np.all(np.sum(v[long] * out[long], axis=-1) > 0)
    np.testing.assert_allclose(norm_out[long], cap, rtol=1e-12)


def test_a_zero_vector_stays_zero_and_shapes_broadcast() -> None:
    v = np.zeros((3, 5, 2))
    v[1, 2] = (3.0, 4.0)
    out = clamp_norm(v, 2.5)
    assert out.shape == v.shape
    np.testing.assert_allclose(out[1, 2], (1.5, 2.0))
    assert np.count_nonzero(out) == 2
