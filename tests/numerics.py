"""Comparing two code paths' floats: a few ulp apart is equal.

Two paths that compute the same numbers in another order (a batched against a per-item
matrix product, another BLAS kernel, another CPU's FMA use) may differ in the last bit or
two; a 1 ulp difference on another machine must not fail the suite. Byte-identity is kept
for determinism (the same path run twice, compared with ``np.testing.assert_array_equal``).
"""
from __future__ import annotations

import numpy as np

RTOL = 1e-12   # relative: ~4500 ulp of float64, far below any modelling difference
ATOL = 1e-12   # absolute, for values at or near zero (m/s, m/s^2 and their squares)


def assert_close(actual, desired, rtol: float = RTOL, atol: float = ATOL, err_msg: str = "") -> None:
    """``actual`` equals ``desired`` but for rounding: same shape, NaN where NaN, |a − d| ≤ atol + rtol·|d|."""
    np.testing.assert_allclose(actual, desired, rtol=rtol, atol=atol, equal_nan=True, err_msg=err_msg)
