"""Numba kernels of one map update: fuse-or-insert, then octant links and their reverse update.

Distances are computed in float64 from the stored float32 coordinates, so a brute-force
reference that does the same arithmetic agrees bit for bit.

Octant of a neighbour q of p: bit 0 set when q.x >= p.x, bit 1 when q.y >= p.y,
bit 2 when q.z >= p.z (index 0..7).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .hashgrid import find_slot, insert_slot, pack_key
from .intervals import find_or_insert, overlap_ranks

SEARCH_SLACK = 1e-6  # search boxes are widened by this fraction so rounding never drops a point


@njit(cache=True)
def box_heads(lo, hi, rank_id, count, keys, heads, x, y, z, r, buf):
    """First point ids of the non-empty cells that overlap the cube [p - r, p + r].

    Returns (buf, n): buf (>= n,) int32, possibly reallocated when too small.
    """
    r = r * (1.0 + SEARCH_SLACK)
    x0, x1 = overlap_ranks(lo, hi, count, 0, x - r, x + r)
    y0, y1 = overlap_ranks(lo, hi, count, 1, y - r, y + r)
    z0, z1 = overlap_ranks(lo, hi, count, 2, z - r, z + r)
    if x1 < x0 or y1 < y0 or z1 < z0:
        return buf, 0
    need = (x1 - x0 + 1) * (y1 - y0 + 1) * (z1 - z0 + 1)
    if need > buf.shape[0]:
        buf = np.empty(2 * need, dtype=np.int32)
    n = 0
    for a in range(x0, x1 + 1):
        kx = pack_key(rank_id[0, a], 0, 0)
        for b in range(y0, y1 + 1):
            kxy = kx | pack_key(0, rank_id[1, b], 0)
            for c in range(z0, z1 + 1):
                s = find_slot(keys, kxy | pack_key(0, 0, rank_id[2, c]))
                if s >= 0:
                    buf[n] = heads[s]
                    n += 1
    return buf, n


@njit(cache=True)
def octant(dx: float, dy: float, dz: float) -> int:
    """Octant index of offset (dx, dy, dz) = neighbour - point."""
    return (dx >= 0.0) + 2 * (dy >= 0.0) + 4 * (dz >= 0.0)


@njit(cache=True)
def dist2(xyz, p: int, q: int) -> float:
    """Squared Euclidean distance of points p and q, float64."""
    dx = np.float64(xyz[q, 0]) - np.float64(xyz[p, 0])
    dy = np.float64(xyz[q, 1]) - np.float64(xyz[p, 1])
    dz = np.float64(xyz[q, 2]) - np.float64(xyz[p, 2])
    return dx * dx + dy * dy + dz * dz


@njit(cache=True)
def _nearest_l1(pts, i, xyz, nxt, bucket_heads, nh, tau):
    """Map point nearest in L1 to frame point i with L1 < tau (ties: smaller id), or -1."""
    x = np.float64(pts[i, 0])
    y = np.float64(pts[i, 1])
    z = np.float64(pts[i, 2])
    best = -1
    best_d = np.inf
    for h in range(nh):
        q = bucket_heads[h]
        while q >= 0:
            d = (abs(np.float64(xyz[q, 0]) - x) + abs(np.float64(xyz[q, 1]) - y)
                 + abs(np.float64(xyz[q, 2]) - z))
            if d < tau and (d < best_d or (d == best_d and q < best)):
                best = q
                best_d = d
            q = nxt[q]
    return best


@njit(cache=True)
def fuse_points(pts, frame, xyz, obs, last, child, nxt, n_points, max_points,
                lo, hi, rank_id, count, keys, heads, half, tau):
    """Fuse each frame point, in frame order, with its L1-nearest map point or insert it.

    pts: (P, 3) float32 world metres. Points inserted earlier in the same frame are map
    points for the later ones. Capacity for P more points, P more intervals per axis and
    P more cells at load <= 1/2 is guaranteed by the caller.
    Returns (ids (P,) int64, is_new (P,) bool, n_points, cells_created, refused).
    """
    p_count = pts.shape[0]
    ids = np.full(p_count, -1, dtype=np.int64)
    is_new = np.zeros(p_count, dtype=np.bool_)
    buf = np.empty(64, dtype=np.int32)
    cells = 0
    refused = 0
    for i in range(p_count):
        x = np.float64(pts[i, 0])
        y = np.float64(pts[i, 1])
        z = np.float64(pts[i, 2])
        buf, nh = box_heads(lo, hi, rank_id, count, keys, heads, x, y, z, tau, buf)
        best = _nearest_l1(pts, i, xyz, nxt, buf, nh, tau)
        if best >= 0:
            ids[i] = best
            obs[best] += 1
            last[best] = frame
            continue
        if n_points >= max_points:
            refused += 1
            continue
        ix = find_or_insert(lo, hi, rank_id, count, 0, x, half)
        iy = find_or_insert(lo, hi, rank_id, count, 1, y, half)
        iz = find_or_insert(lo, hi, rank_id, count, 2, z, half)
        s, created = insert_slot(keys, heads, pack_key(ix, iy, iz))
        cells += created
        p = n_points
        nxt[p] = heads[s]
        heads[s] = p
        xyz[p, 0] = pts[i, 0]
        xyz[p, 1] = pts[i, 1]
        xyz[p, 2] = pts[i, 2]
        obs[p] = 1
        last[p] = frame
        child[p, :] = -1
        ids[i] = p
        is_new[i] = True
        n_points += 1
    return ids, is_new, n_points, cells, refused


@njit(cache=True)
def _offer(child, xyz, q: int, o: int, p: int, d2: float) -> None:
    """Make p the octant-o child of q if it is nearer than the current one (ties: smaller id)."""
    c = child[q, o]
    if c < 0:
        child[q, o] = p
        return
    dc = dist2(xyz, q, c)
    if d2 < dc or (d2 == dc and p < c):
        child[q, o] = p


@njit(cache=True)
def link_octants(xyz, child, nxt, first_new, n_points, lo, hi, rank_id, count, keys, heads,
                 threshold):
    """Octant children of the new points [first_new, n_points) and the reverse update.

    Each new point p gets, per octant, its nearest map point at distance < threshold; each
    older point q within the threshold of p takes p as its child in p's octant when p is
    nearer than q's current child (the paper's reverse update). Afterwards every point's
    children equal a brute-force search over the whole map.
    """
    t2 = threshold * threshold
    buf = np.empty(256, dtype=np.int32)
    best = np.empty(8, dtype=np.float64)
    for p in range(first_new, n_points):
        x = np.float64(xyz[p, 0])
        y = np.float64(xyz[p, 1])
        z = np.float64(xyz[p, 2])
        buf, nh = box_heads(lo, hi, rank_id, count, keys, heads, x, y, z, threshold, buf)
        best[:] = np.inf
        for h in range(nh):
            q = buf[h]
            while q >= 0:
                if q != p:
                    dx = np.float64(xyz[q, 0]) - x
                    dy = np.float64(xyz[q, 1]) - y
                    dz = np.float64(xyz[q, 2]) - z
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 < t2:
                        o = octant(dx, dy, dz)
                        c = child[p, o]
                        if d2 < best[o] or (d2 == best[o] and q < c):
                            child[p, o] = q
                            best[o] = d2
                        if q < first_new:
                            _offer(child, xyz, q, octant(-dx, -dy, -dz), p, d2)
                q = nxt[q]
