"""``fapc evaluate --geometry``: a recorded sequence without labels (the shared TUM desk
sequence), scored as far as geometry alone allows.

The sequence is streamed through the segmenter as a client would stream it (the pose
conventions its reader declares); then, on the finished map (:mod:`fapc.geometry.planes`,
with ``--up``, else the segmenter's own up: the source's, or estimated):

- **floor**: the share of the floor plane's points labelled floor;
- **walls**: the share of the points of large vertical planes labelled wall;
- **desk**: the share of the desk plane's points labelled desk or table;
- **label flips**: how often a point's label changes from one of its observations to the
  next (pooled over every point's consecutive observations), and the share of the points
  seen at least twice that ever changed;
- **regions** (``--regions JSON``, e.g. ``docs/tum_fr1_xyz_monitors.json``): rectangles
  drawn by hand in named frames (the monitors); the confidence and labels of the points
  that frame streamed inside them, and of the finished map's points that project inside
  them onto the frame's surface (depth within ``depth_tolerance``);
- a picture (``--picture PNG``): the finished map's labels projected into frames beside
  their colour images, the regions drawn on them.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fapc.data.frame import Frame
from fapc.data.labels import CLASS_NAMES, IGNORE
from fapc.eval.calibration import HIGH
from fapc.eval.report import write_json
from fapc.geometry import (
    floor_and_desk,
    horizontal_planes,
    point_normals,
    project,
    vertical_planes,
)

log = logging.getLogger(__name__)


class FlipCounter:
    """Per map point: its label at its latest observation, the label changes and the
    consecutive observation pairs seen so far."""

    def __init__(self) -> None:
        self.last = np.full(0, IGNORE, np.uint8)
        self.flips = np.zeros(0, np.int64)
        self.pairs = np.zeros(0, np.int64)

    def observe(self, ids: np.ndarray, labels: np.ndarray) -> None:
        """One frame's touched (U,) int64 unique ids and their (U,) uint8 labels."""
        ids = np.asarray(ids, np.int64)
        if ids.size and ids.max() >= len(self.last):
            grow = int(ids.max()) + 1 - len(self.last)
            self.last = np.concatenate([self.last, np.full(grow, IGNORE, np.uint8)])
            self.flips = np.concatenate([self.flips, np.zeros(grow, np.int64)])
            self.pairs = np.concatenate([self.pairs, np.zeros(grow, np.int64)])
        seen = self.last[ids] != IGNORE
        self.pairs[ids[seen]] += 1
        self.flips[ids[seen]] += self.last[ids[seen]] != labels[seen]
        self.last[ids] = labels

    def figures(self) -> dict[str, Any]:
        twice = self.pairs > 0
        pairs = int(self.pairs.sum())
        return {"observation_pairs": pairs,
                "flip_rate": _num(self.flips.sum() / pairs) if pairs else None,
                "points_seen_twice": int(twice.sum()),
                "points_ever_flipped": _num((self.flips[twice] > 0).mean()) if twice.any()
                else None}


@dataclass
class Streamed:
    """What streaming a sequence left: the segmenter, the frames kept, the flips."""

    seg: Any  # the OnlineSegmenter, its map finished
    frames: dict[int, Frame] = field(default_factory=dict)  # by position in the sequence
    outputs: dict[int, Any] = field(default_factory=dict)  # FrameOutput of the kept frames
    flips: FlipCounter = field(default_factory=FlipCounter)
    centres: list[np.ndarray] = field(default_factory=list)  # (3,) camera centres, world
    skipped: list[str] = field(default_factory=list)


def stream(frames: Iterable[Frame], seg, keep: set[int]) -> Streamed:
    """Step every frame; keep those at the positions ``keep`` and their outputs."""
    from fapc.pipeline import FrameError

    out = Streamed(seg)
    for i, frame in enumerate(frames):
        try:
            step = seg.step(frame)
        except FrameError as err:
            out.skipped.append(f"{i}: {err}")
            continue
        out.flips.observe(step.point_ids, step.labels)
        out.centres.append(np.asarray(frame.pose, np.float64)[:3, 3])
        if i in keep:
            out.frames[i], out.outputs[i] = frame, step
    return out


def _num(value) -> float | None:
    value = float(value)
    return None if np.isnan(value) else round(value, 6)


def label_shares(labels: np.ndarray, top: int = 4) -> dict[str, float]:
    """The ``top`` most frequent classes of (N,) uint8 labels, as shares."""
    if not len(labels):
        return {}
    counts = np.bincount(labels[labels != IGNORE], minlength=len(CLASS_NAMES))
    order = np.argsort(-counts)[:top]
    return {CLASS_NAMES[c]: round(float(counts[c] / len(labels)), 4) for c in order
            if counts[c]}


def _share(labels: np.ndarray, names: Sequence[str]) -> float | None:
    if not len(labels):
        return None
    ids = [CLASS_NAMES.index(n) for n in names]
    return _num(np.isin(labels, ids).mean())


def plane_figures(xyz: np.ndarray, labels: np.ndarray, up: np.ndarray,
                  camera_height: float) -> dict[str, Any]:
    """Floor, desk and wall shares of a map (module docstring)."""
    normals = point_normals(xyz)
    found = floor_and_desk(horizontal_planes(xyz, normals, up), camera_height)
    out: dict[str, Any] = {"map_points": len(xyz), "camera_height_m": round(camera_height, 4)}
    for key, plane, names in (("floor", found.floor, ("floor",)),
                              ("desk", found.desk, ("desk", "table"))):
        if plane is None:
            out[key] = None
            continue
        lab = labels[plane.inliers]
        out[key] = {"height_m": round(plane.offset, 4), "points": len(lab),
                    "share_labelled_" + "_or_".join(names): _share(lab, names),
                    "labels": label_shares(lab)}
    walls = vertical_planes(xyz, normals, up)
    on = np.zeros(len(xyz), bool)
    for p in walls:
        on |= p.inliers
    out["walls"] = {"planes": [_plane(p, labels) for p in walls], "points": int(on.sum()),
                    "share_labelled_wall": _share(labels[on], ("wall",)),
                    "labels": label_shares(labels[on])}
    # every vertical plane however small, so a reader sees what the map holds
    out["vertical_candidates"] = [_plane(p, labels) for p in vertical_planes(
        xyz, normals, up, min_width_m=0.0, min_height_m=0.0, max_planes=4)]
    return out


def _plane(p, labels: np.ndarray) -> dict[str, Any]:
    return {"normal": [round(float(v), 3) for v in p.normal], "offset_m": round(p.offset, 3),
            "width_m": round(p.width_m, 3), "height_m": round(p.height_m, 3),
            "points": int(p.inliers.sum()), "labels": label_shares(labels[p.inliers])}


def read_regions(path: Path) -> dict[int, dict[str, list[int]]]:
    """``{frame position: {name: [x0, y0, x1, y1]}}`` of a regions JSON (``frames``
    key); ValueError naming what is wrong."""
    try:
        data = json.loads(Path(path).read_text())
        frames = data["frames"]
        regions = {int(k): {str(n): [int(v) for v in r] for n, r in rs.items()}
                   for k, rs in frames.items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        raise ValueError(f"--regions {path}: expected {{\"frames\": {{\"0\": {{\"name\": "
                         f"[x0, y0, x1, y1]}}}}}} ({type(err).__name__}: {err})") from None
    for k, rs in regions.items():
        for n, r in rs.items():
            if len(r) != 4 or r[0] >= r[2] or r[1] >= r[3] or min(r) < 0:
                raise ValueError(f"--regions {path}: frame {k} {n!r}: {r} is not "
                                 "[x0, y0, x1, y1] with x0 < x1, y0 < y1")
    return regions


def _inside(rows: np.ndarray, cols: np.ndarray, r: Sequence[int]) -> np.ndarray:
    return (cols >= r[0]) & (cols < r[2]) & (rows >= r[1]) & (rows < r[3])


def _confidences(conf: np.ndarray, labels: np.ndarray) -> dict[str, Any]:
    return {"points": len(conf),
            "median_confidence": _num(np.median(conf)) if len(conf) else None,
            "share_at_least_0.9": _num((conf >= HIGH).mean()) if len(conf) else None,
            "labels": label_shares(labels)}


def region_figures(streamed: Streamed, regions: dict[int, dict[str, list[int]]],
                   depth_tolerance: float = 0.05) -> dict[str, Any]:
    """Per frame and region: the points the frame streamed inside it, and the finished
    map's points projecting inside it onto the frame's surface."""
    mp = streamed.seg.map_points()
    out: dict[str, Any] = {}
    for i, named in regions.items():
        if i not in streamed.frames:
            raise ValueError(f"--regions: frame {i} is not in the sequence (or was skipped)")
        frame, step = streamed.frames[i], streamed.outputs[i]
        own = project(step.xyz, frame.intrinsics, frame.pose)
        every = project(mp.xyz, frame.intrinsics, frame.pose)
        depth = frame.depth[np.clip(every.rows, 0, frame.height - 1),
                            np.clip(every.cols, 0, frame.width - 1)]
        surface = every.visible & (np.abs(depth - every.depth) < depth_tolerance)
        for name, r in named.items():
            a = own.visible & _inside(own.rows, own.cols, r)
            b = surface & _inside(every.rows, every.cols, r)
            out[f"frame {i}: {name}"] = {
                "rectangle": r,
                "streamed": _confidences(step.confidence[a], step.labels[a]),
                "final_map": _confidences(mp.confidence[b], mp.labels[b])}
    return out


def picture(streamed: Streamed, positions: Sequence[int], out: Path,
            regions: dict[int, dict[str, list[int]]] | None = None,
            scale: float = 0.5) -> None:
    """PNG: for each frame, its colour image beside the finished map's labels projected
    into it (surface render, over a grey copy of the image), the regions outlined; the
    sheet resized by ``scale`` (half: a 640x480 pair becomes 640x240)."""
    import cv2

    from fapc.data.labels import PALETTE, colorize

    rows, present = [], set()
    for i in positions:
        frame = streamed.frames[i]
        labels = streamed.seg.render_labels(frame.intrinsics, frame.pose, frame.depth)
        present |= set(np.unique(labels[labels != IGNORE]).tolist())
        grey = cv2.cvtColor(cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
        shown = np.where((labels != IGNORE)[..., None],
                         (0.35 * grey + 0.65 * colorize(labels)).astype(np.uint8), grey // 2)
        left = frame.color.copy()
        for name, r in (regions or {}).get(i, {}).items():
            for img in (left, shown):
                cv2.rectangle(img, (r[0], r[1]), (r[2] - 1, r[3] - 1), (255, 255, 255), 2)
                cv2.putText(img, name, (r[0] + 4, r[1] + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                            (255, 255, 255), 1, cv2.LINE_AA)
        cv2.putText(left, f"frame {i}", (8, frame.height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                    (255, 255, 0), 2, cv2.LINE_AA)
        rows.append(np.hstack([left, shown]))
    sheet = np.vstack(rows)
    if scale != 1:
        sheet = cv2.resize(sheet, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    legend = np.full((20 * ((len(present) + 3) // 4) + 6, sheet.shape[1], 3), 255, np.uint8)
    for k, c in enumerate(sorted(present)):
        x, y = 8 + (k % 4) * (sheet.shape[1] // 4), 16 + 20 * (k // 4)
        cv2.rectangle(legend, (x, y - 11), (x + 14, y + 1), tuple(int(v) for v in PALETTE[c]), -1)
        cv2.putText(legend, CLASS_NAMES[c], (x + 20, y), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0),
                    1, cv2.LINE_AA)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), np.vstack([sheet, legend])[..., ::-1])


__all__ = ["FlipCounter", "Streamed", "label_shares", "picture", "plane_figures",
           "read_regions", "region_figures", "stream"]


def report(streamed: Streamed, up: np.ndarray | None, regions,
           described: dict) -> dict[str, Any]:
    """Every figure of a geometry check as a JSON-ready dict; ``up`` None: the segmenter's
    own (given by the source, or estimated)."""
    mp = streamed.seg.map_points()
    world = streamed.seg.world_info
    if up is None:
        if world.up is None:
            raise ValueError("no frame was fused: the segmenter has no up to use")
        up = np.asarray(world.up, np.float64)
    height = float(np.mean([c @ up for c in streamed.centres])) if streamed.centres else 0.0
    return {**described, "up": [float(v) for v in up],
            "segmenter_world": world._asdict(), "frames": len(streamed.centres),
            "skipped": streamed.skipped,
            "planes": plane_figures(mp.xyz, mp.labels, up, height),
            "label_flips": streamed.flips.figures(),
            "regions": region_figures(streamed, regions) if regions else {}}


def format_report(r: dict[str, Any]) -> str:
    """The lines a person reads."""
    p, f = r["planes"], r["label_flips"]
    w = r["segmenter_world"]
    lines = [f"{r['data']}: {r['frames']} frames, {p['map_points']} map points, weights "
             f"{r['weights']} (temperature {r['temperature']:g}), up {r['up']}; the "
             f"segmenter's up {w['up_source']}, its floor {w['floor_source']} at "
             f"{_f(w['floor_height'])} m"]
    for key, name in (("floor", "floor"), ("desk", "desk or table")):
        v = p[key]
        if v is None:
            lines.append(f"  {key} plane: none found")
            continue
        share = next(x for k, x in v.items() if k.startswith("share"))
        lines.append(f"  {key} plane at {v['height_m']:.3f} m, {v['points']} points: "
                     f"{_pct(share)} labelled {name} ({_shares(v['labels'])})")
    w = p["walls"]
    lines.append(f"  large vertical planes: {len(w['planes'])}, {w['points']} points: "
                 f"{_pct(w['share_labelled_wall'])} labelled wall ({_shares(w['labels'])})")
    lines.append(f"  label flips: {_pct(f['flip_rate'])} of {f['observation_pairs']} "
                 f"consecutive observations; {_pct(f['points_ever_flipped'])} of the "
                 f"{f['points_seen_twice']} points seen twice or more ever changed label")
    for name, v in r["regions"].items():
        for key in ("streamed", "final_map"):
            c = v[key]
            lines.append(f"  {name}, {key.replace('_', ' ')}: {c['points']} points, median "
                         f"confidence {_f(c['median_confidence'])}, {_pct(c['share_at_least_0.9'])}"
                         f" >= 0.9 ({_shares(c['labels'])})")
    return "\n".join(lines)


def _f(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f}%"


def _shares(shares: dict[str, float]) -> str:
    return ", ".join(f"{k} {100 * v:.0f}%" for k, v in shares.items()) or "no points"


def run(args) -> int:
    """``fapc evaluate --geometry --data SEQUENCE``."""
    import sys

    from fapc.data import open_source
    from fapc.data.source import pose_conventions
    from fapc.eval.evaluate import load_model
    from fapc.pipeline import OnlineSegmenter, SegmenterConfig

    try:
        if not args.data or len(args.data) != 1:
            raise ValueError("--geometry scores one recorded sequence: give --data PATH")
        up = None
        if args.up is not None:
            up = np.asarray(args.up, np.float64)
            if up.shape != (3,) or not np.isfinite(up).all() or not np.linalg.norm(up) > 0:
                raise ValueError(f"--up must be three finite numbers, not all 0, got {args.up}")
            up = up / np.linalg.norm(up)
        regions = read_regions(args.regions) if args.regions else {}
        source = open_source(args.data[0])
    except ValueError as err:
        print(f"fapc evaluate: error: {err}", file=sys.stderr)
        return 2
    model = load_model(args.weights, args.device, args.threads)
    # as a client replaying the source would set the session: its declared conventions
    seg = OnlineSegmenter(SegmenterConfig(points_per_frame=args.points, device=args.device,
                                          floor_height=args.floor_height,
                                          **pose_conventions(source)), model=model)
    shown = list(args.picture_frames or sorted(regions) or [0, len(source) - 1])
    frames = (f for i, f in enumerate(source) if args.max_frames is None or i < args.max_frames)
    streamed = stream(frames, seg, set(shown) | set(regions))
    described = {"data": str(args.data[0]), "weights": str(args.weights or "shipped default"),
                 "temperature": float(model.temperature), "points_per_frame": args.points,
                 "floor_height_given": args.floor_height}
    try:
        result = report(streamed, up, regions, described)
    except ValueError as err:
        print(f"fapc evaluate: error: {err}", file=sys.stderr)
        return 2
    print(format_report(result))
    write_json(result, args.json)
    if args.picture is not None:
        picture(streamed, [i for i in shown if i in streamed.frames], args.picture, regions)
        print(f"wrote {args.picture}")
    return 0
