"""``engine.prefetch.prefetch``: a cache hint that compiles for the engine's field arrays and
changes no value."""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit

from pipebed.engine.prefetch import prefetch


@njit(cache=False)
def _hinted_sum(f: np.ndarray) -> float:
    total = 0.0
    for i in range(f.shape[0]):
        for j in range(f.shape[1]):
            prefetch(f, i, j, f.shape[2] - 1)
            for k in range(f.shape[2]):
                total += f[i, j, k]
    return total


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_prefetch_compiles_for_fields_and_changes_nothing(dtype: type) -> None:
    rng = np.random.default_rng(0)
    f = rng.standard_normal((6, 5, 7)).astype(dtype)
    before = f.copy()
    # a C-contiguous field and a strided view of one (the kernels get both kinds)
    for a in (f, f[::2, 1:, ::3]):
        expected = float(np.sum(a.astype(np.float64)))
        assert _hinted_sum(a) == pytest.approx(expected, rel=1e-6)
    np.testing.assert_array_equal(f, before)
