"""Error-driven block quotas (ghap_jax.allocation): hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from ghap_jax.allocation import error_driven_quotas


def test_steep_block_gets_the_components():
    # block A: error 9 at 1, 1 at 5, 0 at 10 -> decreases of 2/component then 0.2;
    # block B: 1 at 1, 0.5 at 5, 0 at 10 -> 0.125 then 0.1. Six to share beyond the minimum:
    # A takes its first 4 (slope 2), then 2 of the next segment (0.2 > 0.125): A 7, B 1
    q = error_driven_quotas([10, 10], [[1, 5], [1, 5]], [[9.0, 1.0], [1.0, 0.5]], 8)
    np.testing.assert_array_equal(q, [7, 1])
    # with 14 to keep: A 5 + 5 (its whole second segment at 0.2), then B's 0.125 segment: 4
    q = error_driven_quotas([10, 10], [[1, 5], [1, 5]], [[9.0, 1.0], [1.0, 0.5]], 14)
    np.testing.assert_array_equal(q, [10, 4])


def test_non_convex_curve_uses_its_lower_envelope():
    # (1, 10), (2, 9.9), (3, 0): the envelope skips k = 2 (decrease 5 per component on
    # [1, 3]); the other block falls 1 per component, so the first block is filled first
    q = error_driven_quotas([3, 4], [[1, 2], [1, 2]], [[10.0, 9.9], [3.0, 2.0]], 5)
    np.testing.assert_array_equal(q, [3, 2])


def test_equal_blocks_split_evenly_ties_to_lower_index():
    q = error_driven_quotas([6, 6, 6], [[1, 3]] * 3, [[4.0, 1.0]] * 3, 8)
    # minimum 1 each, 5 left; every block's first segment falls 1.5 per component (2 of
    # them): blocks 0 and 1 fill theirs (ties go to the lower index), block 2 gets the last
    np.testing.assert_array_equal(q, [3, 3, 2])
    assert q.sum() == 8


def test_bounds_minimum_and_errors():
    q = error_driven_quotas([1, 5], [[1, 1], [2, 4]], [[0.0, 0.0], [3.0, 1.0]], 3, min_quota=1)
    np.testing.assert_array_equal(q, [1, 2])  # the 1-Gaussian block stays whole
    q = error_driven_quotas([4, 4], [[1, 2], [1, 2]], [[1.0, 0.5], [2.0, 1.0]], 8)
    np.testing.assert_array_equal(q, [4, 4])  # everything kept
    with pytest.raises(ValueError, match="outside"):
        error_driven_quotas([4, 4], [[1, 2]] * 2, [[1.0, 0.5]] * 2, 9)
    with pytest.raises(ValueError, match="outside"):
        error_driven_quotas([4, 4], [[1, 2]] * 2, [[1.0, 0.5]] * 2, 1)
    with pytest.raises(ValueError, match="must both be"):
        error_driven_quotas([4, 4], [[1, 2]], [[1.0, 0.5]], 4)
