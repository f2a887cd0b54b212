"""Global coordinate interval trees, one per axis, as flat sorted arrays (numba kernels).

Each axis holds non-overlapping half-open intervals ``[lo, hi)`` kept in rank order
(sorted by ``lo``; as they never overlap, ``hi`` is sorted too), plus the stable id of the
interval at each rank (ids are given in creation order and never change, ranks do).
A coordinate ``x`` that falls in no interval creates ``[x - h, x + h)`` clipped to its
neighbours, as in the paper (section 3.1, supplement algorithm 1).

This is the balanced tree of the paper realised as a sorted array: lookup is a binary
search, O(log n) in the number of intervals; insertion adds an O(n) shift of the ranks,
which is a few hundred entries per axis for a room and a few thousand for a building, so
it costs less than the pointer chasing of a red-black tree.

Arrays (``cap`` = allocated intervals per axis):
    lo, hi: (3, cap) float64, world metres, rank order
    rank_id: (3, cap) int32, interval id at each rank
    count: (3,) int64, intervals per axis
"""

from __future__ import annotations

import numpy as np
from numba import njit

MAX_INTERVALS = 1 << 21  # ids are packed 21 bits per axis into one int64 cell key


@njit(cache=True)
def upper_rank(lo: np.ndarray, axis: int, n: int, x: float) -> int:
    """Largest rank r with lo[axis, r] <= x, or -1."""
    a, b = 0, n
    while a < b:
        m = (a + b) >> 1
        if lo[axis, m] <= x:
            a = m + 1
        else:
            b = m
    return a - 1


@njit(cache=True)
def first_rank_above(hi: np.ndarray, axis: int, n: int, x: float) -> int:
    """Smallest rank r with hi[axis, r] > x, or n."""
    a, b = 0, n
    while a < b:
        m = (a + b) >> 1
        if hi[axis, m] > x:
            b = m
        else:
            a = m + 1
    return a


@njit(cache=True)
def find_interval(lo: np.ndarray, hi: np.ndarray, rank_id: np.ndarray, count: np.ndarray,
                  axis: int, x: float) -> int:
    """Id of the interval of ``axis`` that contains x, or -1 if x lies in a gap."""
    r = upper_rank(lo, axis, count[axis], x)
    if r >= 0 and x < hi[axis, r]:
        return rank_id[axis, r]
    return -1


@njit(cache=True)
def find_or_insert(lo: np.ndarray, hi: np.ndarray, rank_id: np.ndarray, count: np.ndarray,
                   axis: int, x: float, half: float) -> int:
    """Id of the interval containing x, creating ``[x-half, x+half)`` clipped to the gap.

    The caller guarantees capacity for one more interval on ``axis``.
    """
    n = count[axis]
    r = upper_rank(lo, axis, n, x)
    if r >= 0 and x < hi[axis, r]:
        return rank_id[axis, r]
    new_lo = x - half
    new_hi = x + half
    if r >= 0 and hi[axis, r] > new_lo:
        new_lo = hi[axis, r]
    if r + 1 < n and lo[axis, r + 1] < new_hi:
        new_hi = lo[axis, r + 1]
    if not new_hi > x:  # x + half rounds to x at huge coordinates: keep the interval non-empty
        new_hi = np.nextafter(x, np.inf)
    for k in range(n, r + 1, -1):
        lo[axis, k] = lo[axis, k - 1]
        hi[axis, k] = hi[axis, k - 1]
        rank_id[axis, k] = rank_id[axis, k - 1]
    lo[axis, r + 1] = new_lo
    hi[axis, r + 1] = new_hi
    rank_id[axis, r + 1] = n
    count[axis] = n + 1
    return n


@njit(cache=True)
def overlap_ranks(lo: np.ndarray, hi: np.ndarray, count: np.ndarray, axis: int,
                  a: float, b: float) -> tuple[int, int]:
    """Rank range [r0, r1] of the intervals of ``axis`` that overlap [a, b] (empty if r1<r0)."""
    n = count[axis]
    return first_rank_above(hi, axis, n, a), upper_rank(lo, axis, n, b)
