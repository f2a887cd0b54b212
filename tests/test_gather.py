"""The neighbourhood gather (fapc/pipeline/gather.py) against a brute-force reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fapc.pipeline.gather import RowScratch, gather_neighbourhood, neighbour_rows


def gather_reference(query_ids, query_features, index, xyz, stored):
    """One neighbour at a time: the frame's feature when the frame touched it, else the
    stored one; its offset from the query."""
    u, k = index.shape
    feats = np.zeros((u, k, stored.shape[1]), np.float32)
    rel = np.zeros((u, k, 3), np.float32)
    row_of = {int(p): i for i, p in enumerate(query_ids)}
    for i in range(u):
        for j in range(k):
            q = int(index[i, j])
            feats[i, j] = query_features[row_of[q]] if q in row_of else stored[q]
            rel[i, j] = xyz[q] - xyz[query_ids[i]]
    return feats, rel


def random_case(n: int, u: int, k: int, seed: int):
    """A map of n points, u touched (in random order), k neighbours each, padding
    repeating the query as the tree's neighbourhoods do."""
    rng = np.random.default_rng(seed)
    xyz = rng.normal(0, 1, (n, 3)).astype(np.float32)
    stored = rng.normal(0, 1, (n, 4)).astype(np.float16)
    query_ids = rng.choice(n, u, replace=False).astype(np.int64) if u else np.zeros(0, np.int64)
    index = rng.integers(0, n, (u, k)) if n else np.zeros((u, k), np.int64)
    valid = rng.random((u, k)) < 0.7
    index[:, 0], valid[:, 0] = query_ids, True
    index = np.where(valid, index, query_ids[:, None])
    query_features = rng.normal(0, 1, (u, 4)).astype(np.float32)
    return query_ids, query_features, index, valid, xyz, stored


@pytest.mark.parametrize("n,u,k", [
    (0, 0, 9), (1, 0, 9), (1, 1, 1), (1, 1, 9), (5, 5, 9), (50, 3, 9), (50, 50, 4),
    (200, 60, 9), (1000, 300, 16),
])
def test_gather_matches_brute_force(n, u, k):
    query_ids, query_features, index, valid, xyz, stored = random_case(n, u, k, n + u + k)
    scratch = RowScratch()
    got = gather_neighbourhood(query_ids, torch.from_numpy(query_features), index, valid, xyz,
                               stored, scratch)
    feats, rel = gather_reference(query_ids, query_features, index, xyz, stored)
    assert got.features.shape == (u, k, 4) and got.features.dtype == torch.float32
    np.testing.assert_array_equal(got.features.numpy(), feats)
    np.testing.assert_array_equal(got.rel_xyz.numpy(), rel)
    np.testing.assert_array_equal(got.valid.numpy(), valid)
    assert (scratch.table(n) == -1).all()  # left clean for the next frame


def test_rows_name_each_other_neighbour_once():
    query_ids, _, index, _, xyz, _ = random_case(300, 40, 9, 1)
    found = neighbour_rows(query_ids, index, xyz, RowScratch())
    assert np.unique(found.others).size == found.others.size
    assert not np.isin(found.others, query_ids).any()
    table = np.concatenate([query_ids, found.others])  # the id behind every row
    np.testing.assert_array_equal(table[found.rows], index)


def test_the_scratch_table_grows_with_the_map_and_keeps_working():
    scratch = RowScratch()
    for n in (10, 11, 5000, 3):  # each larger map reallocates, a smaller one reuses
        query_ids, query_features, index, valid, xyz, stored = random_case(n, min(n, 7), 9, n)
        got = gather_neighbourhood(query_ids, torch.from_numpy(query_features), index, valid,
                                   xyz, stored, scratch)
        feats, _ = gather_reference(query_ids, query_features, index, xyz, stored)
        np.testing.assert_array_equal(got.features.numpy(), feats)


def test_gradients_reach_the_touched_points_features():
    query_ids, query_features, index, valid, xyz, stored = random_case(40, 10, 9, 2)
    features = torch.from_numpy(query_features).requires_grad_()
    got = gather_neighbourhood(query_ids, features, index, valid, xyz, stored)
    got.features.sum().backward()
    uses = np.array([(index == p).sum() for p in query_ids], np.float32)  # times each is read
    np.testing.assert_array_equal(features.grad.numpy(), np.repeat(uses[:, None], 4, axis=1))
