"""Exact hash of the interval-id triple (ix, iy, iz) of a cell to its bucket of point ids.

This realises the paper's intersection of the three interval nodes' point sets: the
points whose x, y and z fall in intervals ix, iy and iz are exactly the bucket of that
key. Open addressing with linear probing, table size a power of two, load <= 1/2.
A bucket is a singly linked list through the per-point ``next`` array.

Arrays:
    keys: (S,) int64, packed cell key, -1 = empty slot
    heads: (S,) int32, first point id of the bucket (-1 = none)
    next_id: (N,) int32, next point id of the same bucket (-1 = end)
"""

from __future__ import annotations

import numpy as np
from numba import njit

EMPTY = -1


@njit(cache=True)
def pack_key(ix: int, iy: int, iz: int) -> int:
    """One int64 key from three interval ids of at most 21 bits each."""
    return np.int64(ix) | (np.int64(iy) << 21) | (np.int64(iz) << 42)


@njit(cache=True)
def _slot_of(key: int, mask: int) -> int:
    k = np.int64(key)
    k ^= k >> 31
    k *= np.int64(-49064778989728563)  # 0xff51afd7ed558ccd, wraps in int64
    k ^= k >> 29
    return k & mask


@njit(cache=True)
def find_slot(keys: np.ndarray, key: int) -> int:
    """Slot holding ``key``, or -1 if the cell has no point."""
    mask = keys.shape[0] - 1
    s = _slot_of(key, mask)
    while True:
        k = keys[s]
        if k == key:
            return s
        if k == EMPTY:
            return -1
        s = (s + 1) & mask


@njit(cache=True)
def insert_slot(keys: np.ndarray, heads: np.ndarray, key: int) -> tuple[int, bool]:
    """Slot of ``key``, creating an empty bucket if missing; returns (slot, created)."""
    mask = keys.shape[0] - 1
    s = _slot_of(key, mask)
    while True:
        k = keys[s]
        if k == key:
            return s, False
        if k == EMPTY:
            keys[s] = key
            heads[s] = -1
            return s, True
        s = (s + 1) & mask


@njit(cache=True)
def rehash(keys: np.ndarray, heads: np.ndarray, new_size: int) -> tuple[np.ndarray, np.ndarray]:
    """The same buckets in a table of ``new_size`` slots (a power of two)."""
    new_keys = np.full(new_size, EMPTY, dtype=np.int64)
    new_heads = np.full(new_size, -1, dtype=np.int32)
    for s in range(keys.shape[0]):
        if keys[s] != EMPTY:
            t, _ = insert_slot(new_keys, new_heads, keys[s])
            new_heads[t] = heads[s]
    return new_keys, new_heads
