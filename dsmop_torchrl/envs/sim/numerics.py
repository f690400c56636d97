"""Numerical building blocks that reproduce highway-env's scalar code exactly, on arrays.

Exact because (checked by the tests) numpy's ufuncs give the same result on arrays as on scalars,
and the stock code only ever uses numpy ufuncs (``math.tan``/``atan``/``asin``/``pow`` would *not*
be identical to numpy's SIMD versions, so they are never substituted).  The one non-ufunc the stock
code uses, 2-vector ``np.dot`` (BLAS, fused multiply-add), is reproduced by ``rowwise_dot`` with a
batched matmul that calls the same dot kernel, verified at import (``_BATCHED_DOT_OK``); a per-pair
``np.dot`` loop is used otherwise.
"""
from __future__ import annotations

import numpy as np

# Constants as 0-d arrays: numpy combines them with arrays faster than Python floats (same values,
# same rounding).
ZERO, HALF, ONE, TWO = np.array(0.0), np.array(0.5), np.array(1.0), np.array(2.0)
PI, TWO_PI, QUARTER_PI = np.array(np.pi), np.array(2 * np.pi), np.array(np.pi / 4)
NOT_ZERO_EPS = np.array(1e-2)  # highway_env.utils.not_zero's default eps


def batched_dot_is_np_dot() -> bool:
    """Whether ``(A[:, None, :] @ B[:, :, None])`` equals ``np.dot(A[k], B[k])`` bit for bit.

    Stock code computes 2-vector dot products with ``np.dot`` (BLAS ddot, fused multiply-add on
    most CPUs), which plain ``a0*b0 + a1*b1`` does not reproduce.  numpy's matmul on 1x2 @ 2x1
    operands calls the same dot kernel; this checks it on random data."""
    rng = np.random.default_rng(12345)
    for size in (1, 2, 3, 7, 16, 33, 200):
        a = rng.normal(scale=30.0, size=(size, 2))
        b = rng.normal(size=(size, 2))
        batched = (a[:, None, :] @ b[:, :, None]).reshape(-1)
        if not all(batched[k] == np.dot(a[k], b[k]) for k in range(size)):
            return False
    return True


_BATCHED_DOT_OK = batched_dot_is_np_dot()


def rowwise_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``[np.dot(a[k], b[k]) for k]`` for (k, 2) float arrays, with np.dot's rounding."""
    if _BATCHED_DOT_OK:
        return (a[:, None, :] @ b[:, :, None]).reshape(-1)
    return np.array([np.dot(a[k], b[k]) for k in range(len(a))], dtype=np.float64)


def not_zero(x: np.ndarray, eps=NOT_ZERO_EPS) -> np.ndarray:
    """``highway_env.utils.not_zero`` elementwise (x if |x| > eps, else eps for x >= 0 and -eps below):
    ``|x|`` or ``eps`` with the sign of ``x + 0.0``, which is x's sign except for -0.0 (then +0.0, as
    stock's ``x >= 0``)."""
    return np.copysign(np.maximum(np.abs(x), eps), x + ZERO)


def clip(x, lo, hi):
    """Scalar ``np.clip`` (min(max(x, lo), hi)) without the numpy call overhead."""
    if x < lo:
        x = lo
    if x > hi:
        x = hi
    return x


def wrap_to_pi(x: np.ndarray) -> np.ndarray:
    """``highway_env.utils.wrap_to_pi`` on arrays (np.remainder == Python/np.float64 %)."""
    return ((x + PI) % TWO_PI) - PI
