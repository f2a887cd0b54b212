"""Exact snapshot of a GLTree to bytes and back (the service resumes sessions from it).

Format: the magic ``FAPCGLT1`` followed by an uncompressed ``.npz`` (no pickles) holding the
config as JSON, the counters, the live rows of every per-point array, the intervals and
the cell hash table as they are. Loading restores the same ids, links and buckets, so a
restored tree answers every later update and query exactly as the original would.
"""

from __future__ import annotations

import dataclasses
import io
import json
import zipfile

import numpy as np

from .config import GLTreeConfig

MAGIC = b"FAPCGLT1"


def dump(tree) -> bytes:
    """Bytes of ``tree`` (a GLTree), slots included."""
    n = tree.num_points
    arrays: dict[str, np.ndarray] = {
        "config": _json_bytes(dataclasses.asdict(tree.config)),
        "counters": np.array([n, tree._cells, tree.refused_total, tree.frames], np.int64),
        "count": tree._count.copy(),
        "ks": tree._ks, "origin": tree._origin,
        "keys": tree._keys, "heads": tree._heads,
    }
    for name, column in tree._points.columns.items():
        arrays[f"point/{name}"] = column.data[:n]
    meta = []
    for name, column in tree._slots.columns.items():
        arrays[f"slot/{name}"] = column.data[:n]
        meta.append({"name": name, "shape": list(column.shape), "dtype": column.data.dtype.str,
                     "fill": _plain(column.fill)})
    arrays["slots"] = _json_bytes(meta)
    buf = io.BytesIO()
    buf.write(MAGIC)
    np.savez(buf, **arrays)
    return buf.getvalue()


def load(data: bytes, tree_class: type):
    """The ``tree_class`` (GLTree) held by ``data`` (from ``dump``); ValueError if it is
    not a snapshot, or one of a layout this code does not read (an array missing, a config
    field unknown: another release wrote it), naming what differs."""
    if not isinstance(data, bytes | bytearray | memoryview) or bytes(data[:8]) != MAGIC:
        raise ValueError("data is not a GLTree snapshot (bad magic)")
    try:
        with np.load(io.BytesIO(bytes(data[8:])), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ValueError(f"GLTree snapshot is not a readable .npz: {e}") from None
    try:
        return _restore(arrays, tree_class)
    except KeyError as e:
        raise ValueError(f"GLTree snapshot has no {e.args[0]!r} (written by a release with "
                         f"another layout)") from None
    except TypeError as e:  # GLTreeConfig(**fields) with a field it does not know
        raise ValueError(f"GLTree snapshot's config does not fit this release: {e}") from None


def _restore(arrays: dict[str, np.ndarray], tree_class: type):
    """The GLTree (of ``tree_class``) of ``load``'s arrays (KeyError, TypeError: another
    layout)."""
    config = GLTreeConfig(**json.loads(arrays["config"].tobytes()))
    n, cells, refused, frames = (int(v) for v in arrays["counters"])
    tree = tree_class(dataclasses.replace(config, initial_capacity=max(n, 1)))
    for name in tree._points.columns:
        tree._points[name][:n] = arrays[f"point/{name}"]
    for meta in json.loads(arrays["slots"].tobytes()):
        tree._slots.add(meta["name"], tuple(meta["shape"]), np.dtype(meta["dtype"]),
                        meta["fill"])
        tree._slots[meta["name"]][:n] = arrays[f"slot/{meta['name']}"]
    tree.config = config
    tree._n, tree._cells, tree.refused_total, tree.frames = n, cells, refused, frames
    tree._count = arrays["count"].astype(np.int64)
    tree._ks, tree._origin = arrays["ks"].copy(), arrays["origin"].astype(np.int64)
    tree._keys, tree._heads = arrays["keys"].copy(), arrays["heads"].copy()
    return tree


def _json_bytes(obj) -> np.ndarray:
    return np.frombuffer(json.dumps(obj).encode(), dtype=np.uint8)


def _plain(value):
    """A JSON-able fill value."""
    return value.item() if isinstance(value, np.generic) else value
