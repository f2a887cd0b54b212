"""The point convolution's inputs: one gather of every neighbourhood into (U, K, ...) blocks.

A neighbour touched by this frame reads the frame's fused 2D feature (float32, with its
gradients in training); any other reads the map's stored one. One numba pass over the
(U, K) neighbour ids finds, for each, its row in a table of [the U touched points' rows |
the O other neighbours' stored rows] and its offset from the query point; torch then
gathers the features from that table in one ``index_select`` on their device.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from numba import njit

from fapc.gltree.storage import GROWTH


class Gathered(NamedTuple):
    """Inputs of the point convolution for U query points with K neighbours."""

    rel_xyz: torch.Tensor  # (U, K, 3) float32 neighbour minus query, metres
    features: torch.Tensor  # (U, K, C) float32 fused 2D features of the neighbours
    valid: torch.Tensor  # (U, K) bool


class NeighbourRows(NamedTuple):
    """Where each neighbour's feature comes from, for U queries with K neighbours."""

    rows: np.ndarray  # (U, K) int64 row in [query features (U) | stored features of others]
    others: np.ndarray  # (O,) int64 ids of the neighbours the frame did not touch
    rel_xyz: np.ndarray  # (U, K, 3) float32 neighbour minus query, metres


class RowScratch:
    """A per-map (N,) int32 table, id -> row of the current gather, -1 between gathers.

    Kept for the map's life and grown with it, so a gather costs what its neighbourhoods
    hold and not what the map holds (clearing an (N,) table every frame would).
    """

    def __init__(self) -> None:
        self._rows = np.full(0, -1, np.int32)

    def table(self, num_points: int) -> np.ndarray:
        """(>= num_points,) int32, all -1."""
        if self._rows.shape[0] < num_points:
            self._rows = np.full(max(num_points, int(self._rows.shape[0] * GROWTH) + 1024), -1,
                                 np.int32)
        return self._rows


def neighbour_rows(
    query_ids: np.ndarray, index: np.ndarray, xyz: np.ndarray, scratch: RowScratch,
) -> NeighbourRows:
    """:class:`NeighbourRows` of neighbourhoods ``index``.

    Args:
        query_ids: (U,) int64 unique map ids touched by the frame (any order).
        index: (U, K) int64 neighbour ids of each query (column 0 = the point itself).
        xyz: (N, 3) float32 map positions, metres.
        scratch: the map's :class:`RowScratch`.
    """
    ids = np.ascontiguousarray(query_ids, np.int64)
    nbrs = np.ascontiguousarray(index, np.int64)
    rows, others, rel = _neighbour_rows(ids, nbrs, xyz, scratch.table(xyz.shape[0]))
    return NeighbourRows(rows, others, rel)


@njit(cache=True, nogil=True)
def _neighbour_rows(query_ids, index, xyz, row_of):
    """(rows (U, K) int64, others (O,) int64, rel (U, K, 3) float32); ``row_of`` (>= N,)
    int32 is -1 everywhere on entry and left so. Others are numbered in the order they are
    first met."""
    u_count, k = index.shape
    for u in range(u_count):
        row_of[query_ids[u]] = u
    rows = np.empty((u_count, k), np.int64)
    others = np.empty(u_count * k, np.int64)
    rel = np.empty((u_count, k, 3), np.float32)
    o = 0
    for u in range(u_count):
        p = query_ids[u]
        for j in range(k):
            q = index[u, j]
            r = row_of[q]
            if r < 0:
                r = u_count + o
                row_of[q] = r
                others[o] = q
                o += 1
            rows[u, j] = r
            for a in range(3):
                rel[u, j, a] = xyz[q, a] - xyz[p, a]
    for u in range(u_count):
        row_of[query_ids[u]] = -1
    for i in range(o):
        row_of[others[i]] = -1
    return rows, others[:o], rel


def gather_neighbourhood(
    query_ids: np.ndarray,
    query_features: torch.Tensor,
    index: np.ndarray,
    valid: np.ndarray,
    xyz: np.ndarray,
    stored_features: np.ndarray,
    scratch: RowScratch | None = None,
) -> Gathered:
    """Neighbour features: this frame's fused ones for touched points, the map's otherwise.

    Args:
        query_ids: (U,) int64 unique ids touched by the frame.
        query_features: (U, C) float32 their fused features (may carry gradients).
        index: (U, K) int64 neighbour ids (column 0 = the point itself).
        valid: (U, K) bool.
        xyz: (N, 3) float32 map positions (indexable by id).
        stored_features: (N, C) stored fused features of the map (any float dtype).
        scratch: the map's :class:`RowScratch` (a fresh one when None).
    """
    u, k = index.shape
    device = query_features.device
    found = neighbour_rows(query_ids, index, xyz, scratch or RowScratch())
    stored = torch.from_numpy(stored_features[found.others]).to(device)  # (O, C)
    table = torch.cat([query_features, stored.to(query_features.dtype)])  # (U + O, C)
    rows = torch.from_numpy(found.rows).to(device).view(-1)
    feats = table.index_select(0, rows).view(u, k, table.shape[1])  # (U, K, C)
    return Gathered(torch.from_numpy(found.rel_xyz).to(device), feats,
                    torch.from_numpy(valid).to(device))
