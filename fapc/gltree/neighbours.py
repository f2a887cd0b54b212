"""n-ring octree neighbourhoods and Euclidean kNN over the map (numba kernels).

Both return a (Q, K) index array and a (Q, K) validity mask with the same layout:
column 0 is the query point itself (so a point convolution sees dp = 0), then the
neighbours in a deterministic order; rows with fewer than K neighbours are padded with
the query id and ``valid = False``.

Ring chaining rules (``GLTreeConfig.ring_rule``), both breadth first, a point listed once:
    "direction": eight chains leave the point, one per octant o; ring r of chain o is the
        octant-o child of its ring r-1 point (the public code follows the same octant
        direction along a chain). Ring by ring, chains in octant order 0..7; a chain runs
        through an already listed point without listing it again and ends at a missing
        child. At most K rings are walked.
    "breadth": ring r is every octant child (octant order) of every ring r-1 point, in the
        order those were listed: the paper's Omega^n(p) = {L(p') | p' in Omega^(n-1)(p)}.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .kernels import box_heads

RULE_DIRECTION = 0
RULE_BREADTH = 1


@njit(cache=True, nogil=True)
def _listed(row, n: int, c: int) -> bool:
    for j in range(n):  # noqa: SIM110 (numba: no generator expressions)
        if row[j] == c:
            return True
    return False


@njit(cache=True, nogil=True)
def _ring_direction(child, p: int, row, cur) -> int:
    k = row.shape[0]
    row[0] = p
    n = 1
    if n == k:
        return n
    cur[:] = p  # (8,) the end of each octant's chain
    for _ in range(k):
        alive = False
        for o in range(8):
            if cur[o] < 0:
                continue
            c = child[cur[o], o]
            cur[o] = c
            if c < 0:
                continue
            alive = True
            if not _listed(row, n, c):
                row[n] = c
                n += 1
                if n == k:
                    return n
        if not alive:
            break
    return n


@njit(cache=True, nogil=True)
def _ring_breadth(child, p: int, row) -> int:
    k = row.shape[0]
    row[0] = p
    n = 1
    if n == k:
        return n
    start, end = 0, 1
    while start < end:
        for j in range(start, end):
            for o in range(8):
                c = child[row[j], o]
                if c >= 0 and not _listed(row, n, c):
                    row[n] = c
                    n += 1
                    if n == k:
                        return n
        start, end = end, n
    return n


@njit(cache=True, nogil=True)
def ring_kernel(child, ids, k: int, rule: int):
    """n-ring neighbourhoods of ``ids`` (Q,) int64 -> (index (Q, K) int64, valid (Q, K) bool)."""
    q_count = ids.shape[0]
    index = np.empty((q_count, k), dtype=np.int64)
    valid = np.zeros((q_count, k), dtype=np.bool_)
    cur = np.empty(8, dtype=np.int64)
    for i in range(q_count):
        p = ids[i]
        row = index[i]
        if rule == RULE_DIRECTION:
            n = _ring_direction(child, p, row, cur)
        else:
            n = _ring_breadth(child, p, row)
        valid[i, :n] = True
        row[n:] = p
    return index, valid


@njit(cache=True, nogil=True)
def _insert_sorted(best_d, best_i, n: int, d: float, q: int) -> int:
    """Insert (d, q) into the (d, id)-sorted arrays of length n (capacity fixed)."""
    k = best_d.shape[0]
    if n == k and (d > best_d[k - 1] or (d == best_d[k - 1] and q > best_i[k - 1])):
        return n
    j = n if n < k else k - 1
    while j > 0 and (best_d[j - 1] > d or (best_d[j - 1] == d and best_i[j - 1] > q)):
        best_d[j] = best_d[j - 1]
        best_i[j] = best_i[j - 1]
        j -= 1
    best_d[j] = d
    best_i[j] = q
    return n + 1 if n < k else n


@njit(cache=True, nogil=True)
def _knn_one(xyz, nxt, p, ks, count, origin, step, keys, heads, radius, best_d, best_i, buf):
    """K nearest of point p into best_d/best_i; grows the search cube until exact."""
    x = np.float64(xyz[p, 0])
    y = np.float64(xyz[p, 1])
    z = np.float64(xyz[p, 2])
    k = best_d.shape[0]
    while True:
        buf, nh = box_heads(ks, count, origin, step, keys, heads, x, y, z, radius, False, buf)
        n = 0
        inside = 0
        r2 = radius * radius
        for h in range(nh):
            q = buf[h]
            while q >= 0:
                dx = np.float64(xyz[q, 0]) - x
                dy = np.float64(xyz[q, 1]) - y
                dz = np.float64(xyz[q, 2]) - z
                d2 = dx * dx + dy * dy + dz * dz
                inside += d2 <= r2
                n = _insert_sorted(best_d, best_i, n, d2, q)
                q = nxt[q]
        far2 = 0.0  # squared distance to the farthest corner of the map's interval box
        for a in range(3):
            c = np.float64(xyz[p, a])
            lo = (ks[a, 0] + origin[a] - 0.5) * step
            hi = (ks[a, count[a] - 1] + origin[a] + 0.5) * step
            far2 += max(c - lo, hi - c) ** 2
        covers_all = r2 >= far2
        if inside >= k or covers_all:
            return n, buf
        radius *= 1.5


@njit(cache=True, nogil=True)
def knn_kernel(xyz, nxt, ids, k, ks, count, origin, step, keys, heads, radius):
    """Euclidean kNN of ``ids`` (Q,) -> (index (Q, K) int64, valid (Q, K) bool).

    Order: distance, then id; the query itself (distance 0) comes first.
    """
    q_count = ids.shape[0]
    index = np.empty((q_count, k), dtype=np.int64)
    valid = np.zeros((q_count, k), dtype=np.bool_)
    best_d = np.empty(k, dtype=np.float64)
    best_i = np.empty(k, dtype=np.int64)
    buf = np.empty(256, dtype=np.int32)
    for i in range(q_count):
        p = ids[i]
        n, buf = _knn_one(xyz, nxt, p, ks, count, origin, step, keys, heads, radius,
                          best_d, best_i, buf)
        index[i, :n] = best_i[:n]
        index[i, n:] = p
        valid[i, :n] = True
    return index, valid
