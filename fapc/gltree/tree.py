"""GLTree: the dynamic point map of one scan (paper section 3.1), in flat arrays.

Global part: one coordinate interval tree per axis (``intervals.py``) and an exact hash of
the interval triple of a cell to its bucket of point ids (``hashgrid.py``), which is the
intersection of the three interval nodes' point sets. A query gathers the buckets of the
cells within its search radius, taken from the existing intervals of each axis (the
paper's "adjacent intervals", as many as the radius needs), so fusion, octant links and
kNN are exact. Design notes and measurements: docs/gltree.md.

Local part: per point, the nearest point in each of its 8 octants within
``octant_threshold`` (``children``), kept exact under insertion by the reverse update.

Point ids are stable: a point keeps its id, its row in every per-point array, for the life
of the map (and across snapshots), which is what the feature memory of the network needs.
"""

from __future__ import annotations

import logging
from typing import NamedTuple

import numpy as np

from . import box, kernels, neighbours, snapshot
from .config import GLTreeConfig
from .hashgrid import EMPTY, rehash
from .intervals import MAX_OFFSET, cell_order, frame_offsets
from .storage import GROWTH, ColumnStore

# |coordinate| limit of map points, metres: float32 positions are 3.9 mm apart at 32 km,
# a tenth of the fuse threshold; beyond, points that should stay apart merge
MAX_COORDINATE = 32768.0

log = logging.getLogger(__name__)

CORE_COLUMNS = ("xyz", "observations", "last_seen", "children", "next_id")
_RULES = {"direction": neighbours.RULE_DIRECTION, "breadth": neighbours.RULE_BREADTH}


class UpdateResult(NamedTuple):
    """Outcome of ``GLTree.update`` for one frame of P points."""

    ids: np.ndarray  # (P,) int64 map id of each frame point, -1 = refused by the point budget
    is_new: np.ndarray  # (P,) bool, True where the frame point was inserted as a new map point
    num_new: int  # points inserted
    num_fused: int  # frame points fused with a map point (an observation counted each)
    num_refused: int  # new points refused because the map holds max_points


class Neighbourhood(NamedTuple):
    """K neighbours per query; column 0 is the query itself, padding repeats it, invalid."""

    index: np.ndarray  # (Q, K) int64 map ids
    valid: np.ndarray  # (Q, K) bool, False on padding


class GLTree:
    """Global-local tree of one scan: fuse frames of world points, link octants, gather rings.

    Per-point arrays are views of the live rows; re-read them after ``update`` (growth
    reallocates). ``xyz``, ``observations`` and ``last_seen`` are read-only; slots are not.
    """

    def __init__(self, config: GLTreeConfig | None = None) -> None:
        self.config = config if config is not None else GLTreeConfig()
        if not isinstance(self.config, GLTreeConfig):
            raise TypeError(f"config must be a GLTreeConfig, got {type(config).__name__}")
        capacity = self.config.initial_capacity
        if self.config.max_points is not None:
            capacity = min(capacity, self.config.max_points)
        self._points = ColumnStore(capacity)
        self._points.add("xyz", (3,), np.float32, 0)
        self._points.add("observations", (), np.int32, 0)
        self._points.add("last_seen", (), np.int32, -1)
        self._points.add("children", (8,), np.int32, -1)
        self._points.add("next_id", (), np.int32, -1)
        self._slots = ColumnStore(capacity)
        self._n = 0
        self._step = 2.0 * self.config.interval_half_size
        self._ks = np.zeros((3, 256), dtype=np.int64)  # interval trees, see intervals.py
        self._count = np.zeros(3, dtype=np.int64)
        self._origin = np.zeros(3, dtype=np.int64)  # absolute k of the first point's intervals
        self._keys = np.full(1 << 12, EMPTY, dtype=np.int64)
        self._heads = np.full(1 << 12, -1, dtype=np.int32)
        self._cells = 0
        self.refused_total = 0  # new points refused by the budget over the map's life
        self.frames = 0  # updates applied

    # ---- per-point views -------------------------------------------------------------
    @property
    def num_points(self) -> int:
        return self._n

    def _view(self, name: str) -> np.ndarray:
        view = self._points[name][: self._n]
        view.flags.writeable = False
        return view

    @property
    def xyz(self) -> np.ndarray:
        """(N, 3) float32, world metres, read-only."""
        return self._view("xyz")

    @property
    def observations(self) -> np.ndarray:
        """(N,) int32, frame points fused into each point (1 at insertion)."""
        return self._view("observations")

    @property
    def last_seen(self) -> np.ndarray:
        """(N,) int32, frame index of the latest observation of each point."""
        return self._view("last_seen")

    @property
    def num_cells(self) -> int:
        return self._cells

    @property
    def num_intervals(self) -> tuple[int, int, int]:
        return tuple(int(c) for c in self._count)

    # ---- update ----------------------------------------------------------------------
    def update(self, points: np.ndarray, frame_index: int) -> UpdateResult:
        """Fuse one frame of points into the map.

        points: (P, 3) float, world frame, metres (stored as float32).
        frame_index: int, recorded as ``last_seen`` of every point the frame touches.
        Frame points are taken one at a time in Z-order of their lattice cell (ties: frame
        order; ``intervals.cell_order``); a point within L1 < fuse_threshold of a map point
        (inserted earlier in the same frame included) becomes the L1-nearest one (ties:
        smaller id), otherwise it is inserted under the next id, or refused with id -1
        when the map already holds ``max_points``. Then the new points get their octant
        children and are offered to the older points around them (reverse update).
        """
        pts = _validate_points(points)
        frame = _validate_frame_index(frame_index)
        order = cell_order(self._check_extent(pts))
        self._reserve(pts.shape[0])
        cfg = self.config
        first_new = self._n
        max_points = cfg.max_points if cfg.max_points is not None else np.iinfo(np.int64).max
        p = self._points
        ids, is_new, n, cells, refused = kernels.fuse_points(
            pts, order, frame, p["xyz"], p["observations"], p["last_seen"], p["children"],
            p["next_id"], self._n, max_points, self._ks, self._count, self._origin, self._step,
            self._keys, self._heads, cfg.fuse_threshold)
        self._n = int(n)
        self._cells += int(cells)
        kernels.link_octants(p["xyz"], p["children"], p["next_id"], first_new, self._n,
                             self._ks, self._count, self._origin, self._step, self._keys,
                             self._heads, cfg.octant_threshold)
        self.refused_total += int(refused)
        self.frames += 1
        num_new = self._n - first_new
        return UpdateResult(ids, is_new, num_new, pts.shape[0] - num_new - int(refused),
                            int(refused))

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> GLTree:
        """A new tree of the same points moved rigidly: ``rotation`` (3, 3) @ xyz +
        ``translation`` (3,), metres. Every point keeps its id, observations, last frame
        and slot rows; the intervals, cells and octant links are built anew for the new
        positions (none fuse, even where the move brings two within the fuse threshold:
        L1 distances are not invariant under rotation). ``ValueError`` (this tree
        unchanged) when the moved points are out of reach."""
        from fapc.geometry.backproject import rotate

        pts = _validate_points(rotate(self.xyz, rotation) + np.asarray(translation))
        out = GLTree(self.config)
        n = self._n
        if n:
            order = np.arange(n, dtype=np.int64)
            out._check_extent(pts)
            out._reserve(n)
            p = out._points
            _, _, count, cells, _ = kernels.fuse_points(
                pts, order, 0, p["xyz"], p["observations"], p["last_seen"], p["children"],
                p["next_id"], 0, n, out._ks, out._count, out._origin, out._step, out._keys,
                out._heads, 0.0)
            out._n, out._cells = int(count), int(cells)
            kernels.link_octants(p["xyz"], p["children"], p["next_id"], 0, n, out._ks,
                                 out._count, out._origin, out._step, out._keys, out._heads,
                                 self.config.octant_threshold)
            p["observations"][:n] = self.observations
            p["last_seen"][:n] = self.last_seen
        out._slots = ColumnStore(out._points.capacity)
        for name, column in self._slots.columns.items():
            out._slots.add(name, column.shape, column.data.dtype, column.fill)[:n] = \
                self._slots[name][:n]
        out.refused_total, out.frames = self.refused_total, self.frames
        return out

    def check_points(self, points: np.ndarray) -> None:
        """``ValueError`` naming the problem when :meth:`update` would refuse ``points``
        (wrong shape, NaN or inf, farther from the map than the interval keys reach);
        nothing changes. Lets a caller refuse a frame before doing any work on it."""
        pts = _validate_points(points)
        self._offsets(pts, self._frame_origin(pts))

    def _check_extent(self, pts: np.ndarray) -> np.ndarray:
        """(P, 3) int64 relative interval indices of ``pts``; the origin is fixed at the first
        point ever given; frames beyond the key range are refused (the tree unchanged)."""
        if pts.shape[0] == 0:
            return np.zeros((0, 3), np.int64)
        origin = self._frame_origin(pts)
        offsets = self._offsets(pts, origin)
        self._origin = origin
        return offsets

    def _frame_origin(self, pts: np.ndarray) -> np.ndarray:
        """The origin ``pts`` would be keyed from: the map's, or on an empty map the
        intervals of the first of ``pts``."""
        if self._n == 0 and self._count.max() == 0 and pts.shape[0]:
            return frame_offsets(pts[:1], self._step, np.zeros(3, np.int64))[0]
        return self._origin

    def _offsets(self, pts: np.ndarray, origin: np.ndarray) -> np.ndarray:
        # checked in float64: a far point would overflow int64 and wrap into range
        rel = np.floor(pts.astype(np.float64) / self._step + 0.5) - origin
        if rel.size and np.abs(rel).max() > MAX_OFFSET:
            raise ValueError(f"points lie more than {MAX_OFFSET} intervals "
                             f"({MAX_OFFSET * self._step:.0f} m) from the map's first point")
        return rel.astype(np.int64)

    def _reserve(self, p_count: int) -> None:
        """Capacity for p_count more points, intervals per axis and cells."""
        needed = self._n + p_count
        if self.config.max_points is not None:
            needed = min(needed, self.config.max_points)
        if self._points.reserve(needed):
            self._slots.reserve(self._points.capacity)
        if int(self._count.max()) + p_count > self._ks.shape[1]:
            size = max(int(self._count.max()) + p_count, int(self._ks.shape[1] * GROWTH) + 1)
            self._ks = _grow_cols(self._ks, size)
        if 2 * (self._cells + p_count) > self._keys.shape[0]:
            size = 1 << int(np.ceil(np.log2(2 * (self._cells + p_count))))
            self._keys, self._heads = rehash(self._keys, self._heads, size)

    # ---- neighbourhoods --------------------------------------------------------------
    def ring_neighbours(self, ids: np.ndarray, k: int, rule: str | None = None) -> Neighbourhood:
        """n-ring octree neighbourhoods (rules in ``neighbours.py``; default config.ring_rule).

        ids: (Q,) int map ids. Returns index (Q, K) int64 and valid (Q, K) bool; column 0 is
        the query, padding repeats the query id with valid False.
        """
        q = self._validate_ids(ids)
        k = _validate_k(k)
        rule = self.config.ring_rule if rule is None else rule
        if rule not in _RULES:
            raise ValueError(f"rule must be one of {tuple(_RULES)}, got {rule!r}")
        index, valid = neighbours.ring_kernel(self._points["children"], q, k, _RULES[rule])
        return Neighbourhood(index, valid)

    def knn(self, ids: np.ndarray, k: int) -> Neighbourhood:
        """Euclidean k nearest map points (the query first, then by distance, then id).

        ids: (Q,) int map ids. Returns index (Q, K) int64 and valid (Q, K) bool; padded as
        ``ring_neighbours`` when the map holds fewer than K points.
        """
        q = self._validate_ids(ids)
        k = _validate_k(k)
        if q.shape[0] == 0:
            return Neighbourhood(np.empty((0, k), np.int64), np.empty((0, k), bool))
        p = self._points
        index, valid = neighbours.knn_kernel(
            p["xyz"], p["next_id"], q, k, self._ks, self._count, self._origin, self._step,
            self._keys, self._heads, self._knn_radius(k))
        return Neighbourhood(index, valid)

    def _knn_radius(self, k: int) -> float:
        """First search radius of kNN: about where k points lie on a surface sampled at the
        fuse threshold (the search doubles it until the answer is exact)."""
        return 0.7 * self.config.fuse_threshold * float(np.sqrt(k))

    def points_in_box(self, lo: np.ndarray, hi: np.ndarray, method: str = "auto") -> np.ndarray:
        """Ids of the map points with lo <= xyz <= hi on every axis (bounds included).

        lo, hi: (3,) float, world metres. method: "cells" walks the buckets of the cells
        that overlap the box, "scan" compares every point, "auto" the cells unless the box
        holds so much of the map that the scan is cheaper (``box.py``). Every method gives
        the same answer. Returns (M,) int64 ids, ascending.
        """
        return box.points_in_box(self, lo, hi, method)

    def children(self, ids: np.ndarray) -> np.ndarray:
        """Octant children of ``ids`` (Q,): (Q, 8) int64 map ids, -1 = no point in that octant.

        Octant o of point p holds points q with bit 0 of o set iff q.x >= p.x, bit 1 iff
        q.y >= p.y, bit 2 iff q.z >= p.z.
        """
        q = self._validate_ids(ids)
        return self._points["children"][q].astype(np.int64)

    def _validate_ids(self, ids: np.ndarray) -> np.ndarray:
        arr = np.asarray(ids)
        if arr.ndim != 1:
            raise ValueError(f"ids must have shape (Q,), got {arr.shape}")
        if arr.size and not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"ids must be integers, got dtype {arr.dtype}")
        arr = arr.astype(np.int64, copy=False)
        if arr.size and (arr.min() < 0 or arr.max() >= self._n):
            raise ValueError(f"ids must lie in [0, {self._n}), got range "
                             f"[{arr.min()}, {arr.max()}]")
        return np.ascontiguousarray(arr)

    # ---- slots -----------------------------------------------------------------------
    def add_slot(self, name: str, shape: tuple[int, ...], dtype, fill=0) -> np.ndarray:
        """Add per-point storage ``name`` of per-point ``shape`` and ``dtype``, grown with the
        map; existing and future points start at ``fill``. Returns the (N, *shape) view."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"slot name must be a non-empty str, got {name!r}")
        if name in self._slots or name in CORE_COLUMNS:
            raise ValueError(f"slot name {name!r} already exists")
        shape = tuple(int(s) for s in shape)
        if any(s < 1 for s in shape):
            raise ValueError(f"slot shape must be positive, got {shape}")
        self._slots.add(name, shape, np.dtype(dtype), fill)
        return self.slot(name)

    def slot(self, name: str) -> np.ndarray:
        """(N, *shape) writable view of slot ``name``."""
        if name not in self._slots:
            raise ValueError(f"slot {name!r} does not exist; slots: {self.slot_names}")
        return self._slots[name][: self._n]

    @property
    def slot_names(self) -> list[str]:
        return list(self._slots.columns)

    # ---- memory and snapshots --------------------------------------------------------
    def nbytes(self, include_slots: bool = False) -> int:
        """Bytes allocated by the map (per-point arrays incl. reserve, intervals, cell hash)."""
        total = self._points.nbytes() + self._keys.nbytes + self._heads.nbytes
        total += self._ks.nbytes + self._count.nbytes + self._origin.nbytes
        return total + (self._slots.nbytes() if include_slots else 0)

    def row_bytes(self, include_slots: bool = False) -> int:
        """Bytes of one point's row of the per-point arrays: what every point costs at the
        least (growth reserve, intervals and the cell hash come on top)."""
        return self._points.row_bytes() + (self._slots.row_bytes() if include_slots else 0)

    def nbytes_per_point(self, include_slots: bool = False) -> float:
        """Allocated map bytes per point; slots excluded unless ``include_slots``."""
        return self.nbytes(include_slots) / max(self._n, 1)

    def to_bytes(self) -> bytes:
        """Exact snapshot of the whole structure, slots included (see ``snapshot.py``)."""
        return snapshot.dump(self)

    @classmethod
    def from_bytes(cls, data: bytes) -> GLTree:
        """The tree a ``to_bytes`` snapshot holds."""
        return snapshot.load(data, cls)


def _grow_cols(a: np.ndarray, size: int) -> np.ndarray:
    new = np.zeros((a.shape[0], size), dtype=a.dtype)
    new[:, : a.shape[1]] = a
    return new


def _validate_points(points: np.ndarray) -> np.ndarray:
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"points must be numeric, got dtype {arr.dtype}")
    with np.errstate(over="ignore", invalid="ignore"):
        pts = np.ascontiguousarray(arr, dtype=np.float32)
    if pts.size and not np.isfinite(pts).all():
        bad = np.nonzero(~np.isfinite(pts).all(axis=1))[0]
        what = "NaN" if np.isnan(pts[bad[0]]).any() else "inf (or beyond float32 range)"
        raise ValueError(f"points contain {what} in {bad.size} rows, first at row {bad[0]}")
    if pts.size and np.abs(pts).max() > MAX_COORDINATE:
        bad = np.nonzero((np.abs(pts) > MAX_COORDINATE).any(axis=1))[0]
        raise ValueError(
            f"points lie more than {MAX_COORDINATE:.0f} m from the world origin ({bad.size} "
            f"rows, first at row {bad[0]}: {pts[bad[0]].tolist()}); positions are float32, "
            f"{np.spacing(np.float32(MAX_COORDINATE)) * 1000:.1f} mm apart there and "
            "coarser beyond: give poses in a local frame (subtract a fixed offset)")
    return pts


def _validate_frame_index(frame_index: int) -> int:
    if isinstance(frame_index, bool) or not isinstance(frame_index, int | np.integer):
        raise ValueError(f"frame_index must be an int, got {type(frame_index).__name__}")
    if not -(2**31) <= int(frame_index) < 2**31:
        raise ValueError(f"frame_index must fit int32, got {frame_index}")
    return int(frame_index)


def _validate_k(k: int) -> int:
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1:
        raise ValueError(f"k must be an int >= 1, got {k!r}")
    return int(k)
