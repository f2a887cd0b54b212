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
from .intervals import insert_interval, lattice_index, overlap_ranks

SEARCH_SLACK = 1e-6  # search balls are widened by this fraction so rounding never drops a point


@njit(cache=True, nogil=True)
def _gap(c: float, k: int, origin: int, step: float) -> float:
    """Distance from coordinate c to lattice interval k (0 inside)."""
    lo = (k + origin - 0.5) * step
    hi = lo + step
    return max(0.0, lo - c, c - hi)


@njit(cache=True, nogil=True)
def box_heads(ks, count, origin, step, keys, heads, x, y, z, r, l1, buf):
    """First point ids of the non-empty cells within distance r of (x, y, z).

    Cells are the existing interval triples whose box is within r (L1 if ``l1`` else
    Euclidean) of the point. Returns (buf, n): buf (>= n,) int32, reallocated if too small.
    """
    r = r * (1.0 + SEARCH_SLACK)
    x0, x1 = overlap_ranks(ks, count, 0, lattice_index(x - r, step, origin[0]),
                           lattice_index(x + r, step, origin[0]))
    y0, y1 = overlap_ranks(ks, count, 1, lattice_index(y - r, step, origin[1]),
                           lattice_index(y + r, step, origin[1]))
    z0, z1 = overlap_ranks(ks, count, 2, lattice_index(z - r, step, origin[2]),
                           lattice_index(z + r, step, origin[2]))
    need = (x1 - x0) * (y1 - y0) * (z1 - z0)
    if need > buf.shape[0]:
        buf = np.empty(2 * need, dtype=np.int32)
    lim = r if l1 else r * r
    n = 0
    for a in range(x0, x1):
        kx = ks[0, a]
        gx = _gap(x, kx, origin[0], step)
        gx = gx if l1 else gx * gx
        for b in range(y0, y1):
            ky = ks[1, b]
            gy = _gap(y, ky, origin[1], step)
            gxy = gx + (gy if l1 else gy * gy)
            if gxy > lim:
                continue
            for c in range(z0, z1):
                kz = ks[2, c]
                gz = _gap(z, kz, origin[2], step)
                if gxy + (gz if l1 else gz * gz) > lim:
                    continue
                s = find_slot(keys, pack_key(kx, ky, kz))
                if s >= 0:
                    buf[n] = heads[s]
                    n += 1
    return buf, n


@njit(cache=True, nogil=True)
def octant(dx: float, dy: float, dz: float) -> int:
    """Octant index of offset (dx, dy, dz) = neighbour - point."""
    return (dx >= 0.0) + 2 * (dy >= 0.0) + 4 * (dz >= 0.0)


@njit(cache=True, nogil=True)
def dist2(xyz, p: int, q: int) -> float:
    """Squared Euclidean distance of points p and q, float64."""
    dx = np.float64(xyz[q, 0]) - np.float64(xyz[p, 0])
    dy = np.float64(xyz[q, 1]) - np.float64(xyz[p, 1])
    dz = np.float64(xyz[q, 2]) - np.float64(xyz[p, 2])
    return dx * dx + dy * dy + dz * dz


@njit(cache=True, nogil=True)
def _scan_l1(xyz, nxt, q, x, y, z, tau, best, best_d):
    """Fold the bucket starting at q into (best, best_d): L1 < tau, nearest, smaller id."""
    while q >= 0:
        d = (abs(np.float64(xyz[q, 0]) - x) + abs(np.float64(xyz[q, 1]) - y)
             + abs(np.float64(xyz[q, 2]) - z))
        if d < tau and (d < best_d or (d == best_d and q < best)):
            best = q
            best_d = d
        q = nxt[q]
    return best, best_d


@njit(cache=True, nogil=True)
def _nearest_l1(x, y, z, own_slot, xyz, nxt, ks, count, origin, step, keys, heads, tau, buf):
    """Map point L1-nearest to (x, y, z) with L1 < tau (ties: smaller id), or -1.

    The point's own cell is scanned first; the search of the other cells then only needs
    the radius of the best distance found there. Returns (best, buf).
    """
    best = -1
    best_d = np.inf
    if own_slot >= 0:
        best, best_d = _scan_l1(xyz, nxt, heads[own_slot], x, y, z, tau, best, best_d)
    r = min(tau, best_d)
    buf, nh = box_heads(ks, count, origin, step, keys, heads, x, y, z, r, True, buf)
    for h in range(nh):
        best, best_d = _scan_l1(xyz, nxt, buf[h], x, y, z, tau, best, best_d)
    return best, buf


@njit(cache=True, nogil=True)
def fuse_points(pts, order, frame, xyz, obs, last, child, nxt, n_points, max_points,
                ks, count, origin, step, keys, heads, tau):
    """Fuse each frame point, in ``order``, with its L1-nearest map point or insert it.

    pts: (P, 3) float32 world metres; order: (P,) int64 permutation. Points inserted earlier
    in the same frame are map points for the later ones. The caller guarantees capacity
    for P more points, P more intervals per axis and P more cells at load <= 1/2.
    Returns (ids (P,) int64, is_new (P,) bool, n_points, cells_created, refused).
    """
    p_count = pts.shape[0]
    ids = np.full(p_count, -1, dtype=np.int64)
    is_new = np.zeros(p_count, dtype=np.bool_)
    buf = np.empty(64, dtype=np.int32)
    cells = 0
    refused = 0
    for j in range(p_count):
        i = order[j]
        x = np.float64(pts[i, 0])
        y = np.float64(pts[i, 1])
        z = np.float64(pts[i, 2])
        kx = lattice_index(x, step, origin[0])
        ky = lattice_index(y, step, origin[1])
        kz = lattice_index(z, step, origin[2])
        key = pack_key(kx, ky, kz)
        best, buf = _nearest_l1(x, y, z, find_slot(keys, key), xyz, nxt, ks, count, origin,
                                step, keys, heads, tau, buf)
        if best >= 0:
            ids[i] = best
            obs[best] += 1
            last[best] = frame
            continue
        if n_points >= max_points:
            refused += 1
            continue
        insert_interval(ks, count, 0, kx)
        insert_interval(ks, count, 1, ky)
        insert_interval(ks, count, 2, kz)
        s, created = insert_slot(keys, heads, key)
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


@njit(cache=True, nogil=True)
def _offer(child, xyz, q: int, o: int, p: int, d2: float) -> None:
    """Make p the octant-o child of q if it is nearer than the current one (ties: smaller id)."""
    c = child[q, o]
    if c < 0:
        child[q, o] = p
        return
    dc = dist2(xyz, q, c)
    if d2 < dc or (d2 == dc and p < c):
        child[q, o] = p


@njit(cache=True, nogil=True)
def link_octants(xyz, child, nxt, first_new, n_points, ks, count, origin, step, keys, heads,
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
        buf, nh = box_heads(ks, count, origin, step, keys, heads, x, y, z, threshold, False,
                            buf)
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
