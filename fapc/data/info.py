"""``fapc data info PATH``: detect a dataset's format and describe the scan."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

from fapc.data.readers import open_source
from fapc.data.source import FrameSource, detect_format, labels_reason


@dataclass(frozen=True)
class SourceInfo:
    """What ``fapc data info`` reports about one scan."""

    path: str
    format: str  # "scannet", "sens" or "tum"
    layout: str | None  # scannet: "SensReader export" or "scannet_frames_25k"; else None
    name: str
    frames: int  # readable frames
    width: int  # depth resolution, pixels
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    valid_poses: int  # frames with a usable camera-to-world pose
    has_labels: bool  # label images whose NYU40 ids are known
    labels_reason: str  # why has_labels is what it is (ScanNet: what --label-map to pass)
    damage: str | None  # why a damaged file ends early (.sens), else None


def describe(path: str | Path, label_map: str | None = None, **options: object) -> SourceInfo:
    """Open the scan at ``path`` (``label_map`` and reader ``options`` passed on) and
    summarise it."""
    fmt = detect_format(path)
    source: FrameSource = open_source(path, label_map=label_map, **options)
    k = source.intrinsics
    damage = getattr(source, "damage", None)
    return SourceInfo(
        path=str(path), format=fmt, layout=getattr(source, "layout", None),
        name=source.name, frames=len(source),
        width=k.width, height=k.height, fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy,
        valid_poses=len(source) - len(source.invalid_pose_indices()),
        has_labels=bool(source.has_labels), labels_reason=labels_reason(source),
        damage=None if damage is None else str(damage),
    )


def format_info(info: SourceInfo) -> str:
    """The human-readable report."""
    lines = [
        f"path        {info.path}",
        f"format      {info.format}" + (f" ({info.layout} layout)" if info.layout else ""),
        f"name        {info.name}",
        f"frames      {info.frames}",
        f"resolution  {info.width}x{info.height} (depth; colour brought to it)",
        f"intrinsics  fx {info.fx:.3f}  fy {info.fy:.3f}  cx {info.cx:.3f}  cy {info.cy:.3f}",
        f"poses       {info.valid_poses} of {info.frames} valid",
        f"labels      {'yes' if info.has_labels else 'no'}: {info.labels_reason}",
    ]
    if info.damage:
        lines.append(f"damage      {info.damage}")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", type=Path, help="ScanNet scan folder (SensReader export or "
                        "scannet_frames_25k scene), .sens file or TUM folder")
    parser.add_argument("--camera", default=None,
                        help="TUM only: freiburg1, freiburg2 or freiburg3 (default: the one "
                        "the folder name says, rgbd_dataset_freiburg3_... -> freiburg3; else "
                        "freiburg1)")
    parser.add_argument("--label-map", default=None, metavar="PATH|nyu40",
                        help="ScanNet only: what label-filt holds, scannetv2-labels.combined.tsv "
                        "(ScanNet ids) or 'nyu40' (default: found out from the scan; "
                        "scannet_frames_25k label/ holds NYU40 ids)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead")


def run(args: argparse.Namespace) -> int:
    options = {} if args.camera is None else {"camera": args.camera}
    try:
        if args.camera is not None and detect_format(args.path) != "tum":
            raise ValueError(f"--camera: only for TUM RGB-D folders, and {args.path} is "
                             f"a {detect_format(args.path)} scan (its camera is in the files)")
        info = describe(args.path, args.label_map, **options)
    except (ValueError, TypeError) as err:
        print(f"fapc data info: {err}", file=sys.stderr)
        return 1
    print(json.dumps(asdict(info)) if args.json else format_info(info))
    return 0
