"""Snapshot of one scan's state: the segmenter's settings and counters, then the GLTree.

Format: ``FAPCSEG1``, a little-endian uint32 header length, a UTF-8 JSON header
(version, segmenter config, frames seen, session intrinsics, the model's config, the
world frame: ``WorldFrame.to_dict``) and the GLTree snapshot (``GLTree.to_bytes``, feature
memory slots included). The model itself is not saved: a restored segmenter is given the
same model. Version 1 (before world frames) is read as a scan in the client's own world,
+z up and the floor at z = 0, as that release assumed.
"""

from __future__ import annotations

import json
import struct
from dataclasses import asdict, replace
from typing import Any

from fapc.data.frame import Intrinsics
from fapc.gltree import GLTree
from fapc.pipeline import memory
from fapc.pipeline.types import SegmenterConfig
from fapc.pipeline.world import WorldFrame

MAGIC = b"FAPCSEG1"
VERSION = 2
READS = (1, 2)  # versions this release restores


def dump_state(seg: Any) -> bytes:
    header = {
        "version": VERSION,
        "config": seg.config.to_dict(),
        "frames_seen": seg.frames_seen,
        "intrinsics": asdict(seg.intrinsics) if seg.intrinsics is not None else None,
        "model_config": seg.model.config.to_dict(),
        "world": seg.world.to_dict(),
    }
    blob = json.dumps(header).encode()
    return MAGIC + struct.pack("<I", len(blob)) + blob + seg.tree.to_bytes()


def load_state(cls: type, data: bytes, model: Any) -> Any:
    """A ``cls`` (OnlineSegmenter) restored from :func:`dump_state` bytes."""
    data = bytes(data)
    if data[:8] != MAGIC or len(data) < 12:
        raise ValueError("state bytes are not an OnlineSegmenter snapshot (bad magic)")
    (size,) = struct.unpack("<I", data[8:12])
    try:
        header = json.loads(data[12:12 + size].decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"state header is corrupt: {exc}") from None
    if not isinstance(header, dict) or header.get("version") not in READS:
        version = header.get("version") if isinstance(header, dict) else None
        raise ValueError(f"state version {version!r} is not one of {READS}")
    try:
        return _restore(cls, header, data[12 + size:], model)
    except KeyError as e:
        raise ValueError(f"state header has no {e.args[0]!r} (written by a release with "
                         f"another layout)") from None
    except TypeError as e:  # Intrinsics(**fields) with a field it does not know
        raise ValueError(f"state header does not fit this release: {e}") from None


def _restore(cls: type, header: dict[str, Any], tree_bytes: bytes, model: Any) -> Any:
    """:func:`load_state` once the header is read (KeyError, TypeError: another layout)."""
    config = SegmenterConfig.from_dict(header["config"])
    if header["version"] == 1:  # the client's world as it is: +z up, floor at 0
        config = replace(config, world_up=(0.0, 0.0, 1.0), floor_height=0.0)
    seg = cls(config, model=model)
    if json.loads(json.dumps(seg.model.config.to_dict())) != header["model_config"]:
        raise ValueError("state was made with a different model configuration")
    tree = GLTree.from_bytes(tree_bytes)
    memory.add_missing_slots(tree)  # an older release's snapshot
    memory.check_slots(tree, seg.model.feature_2d_dim, seg.model.feature_dim)
    seg.tree = tree
    seg.frames_seen = int(header["frames_seen"])
    seg.world = WorldFrame.from_dict(seg.world.settings, header["world"]) \
        if header["version"] >= 2 else WorldFrame.identity(seg.world.settings)
    if header["intrinsics"] is not None:
        seg.intrinsics = Intrinsics(**header["intrinsics"])
    return seg
