"""ScanNet scan folders: reading them (both of ScanNet's layouts) and writing them.

Export layout (ScanNet's ``SensReader`` export with the scan's ``_2d-label-filt.zip`` and
``_2d-instance-filt.zip`` unpacked beside it; what ``fapc data synth`` writes)::

    color/N.jpg                    colour, any resolution (brought to the depth's)
    depth/N.png                    uint16 depth, millimetres (``depth_scale`` per metre)
    pose/N.txt                     4x4 camera-to-world text; ``-inf`` rows = invalid pose
    intrinsic/intrinsic_depth.txt  4x4 text, depth camera
    intrinsic/intrinsic_color.txt  4x4 text, colour camera
    label-filt/N.png               optional uint16 label ids (colour resolution in ScanNet):
                                   ScanNet category ids in ScanNet's own exports, NYU40 ids
                                   in scans fapc writes (:mod:`fapc.data.scannet_labels`)
    instance-filt/N.png            optional uint16 instance ids
    synthetic.json, fapc-labels.json   optional: written by fapc (label-filt holds NYU40 ids)

``scannet_frames_25k`` layout (ScanNet's 2D benchmark frames, every 100th frame; also
``scannet_frames_test``, which has no label images): the same ``color/ depth/ pose/``,
with ``intrinsics_depth.txt`` and ``intrinsics_color.txt`` in the scene folder,
``label/N.png`` of NYU40 ids and ``instance/N.png`` of NYU40 id x 1000 + instance id
(:mod:`fapc.data.scannet_layout`, which tells the two apart).

``N`` is a frame number, written plainly (``SensReader``'s export: ``0.png``) or
zero-padded (the ``scannet_frames_25k`` release: ``000100.png``, frame 100 of the
sequence); each frame's files share the depth file's name. Frames are sorted by that
number.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType

import numpy as np

from fapc.data import _imageio as io
from fapc.data.frame import Frame, Intrinsics
from fapc.data.scannet_labels import WRITER_MARK, LabelMap, resolve_label_ids
from fapc.data.scannet_layout import scan_layout
from fapc.data.source import DatasetError, check_position, usable_pose, warn_invalid_poses

logger = logging.getLogger(__name__)

SCANNET_FPS = 30.0  # ScanNet streams at 30 Hz; exports carry no timestamps


def parse_matrix_text(path: Path, frame: int | None, what: str) -> np.ndarray:
    """A 4x4 matrix text file -> (4, 4) float64; ``-inf``/``nan`` entries are kept."""
    if not path.is_file():
        raise DatasetError(f"{what} file is missing", path=path, frame=frame)
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except (ValueError, UnicodeDecodeError) as err:
        raise DatasetError(f"{what} text is not numbers ({err})", path=path, frame=frame) from None
    if values.size != 16:
        raise DatasetError(
            f"{what} text must hold a 4x4 matrix (16 numbers), got {values.size}",
            path=path, frame=frame,
        )
    return values.reshape(4, 4)


def _frame_stems(depth_dir: Path) -> list[tuple[int, str]]:
    """(frame number, file stem) of each ``depth/N.png``, by number; the stem is kept
    because zero-padded names (``000100``) do not round-trip through ``int``."""
    frames: dict[int, str] = {}
    for p in depth_dir.glob("*.png"):
        if not (p.stem.isascii() and p.stem.isdigit()):  # "²" is a digit to isdigit
            logger.debug("ignoring %s: not a frame number", p)
            continue
        number = int(p.stem)
        if number in frames:
            first, second = sorted((frames[number], p.stem))
            raise DatasetError(f"{first}.png and {second}.png are both frame {number}",
                               path=depth_dir)
        frames[number] = p.stem
    return sorted(frames.items())


class ScanNetReader:
    """Frames of one ScanNet scan folder, either layout, decoded lazily.

    Args:
        root: the scan folder (holds color/ depth/ pose/ and intrinsic/ or
            intrinsics_depth.txt; ``layout`` says which layout it is).
        max_frames: keep at most this many frames (after ``frame_step``).
        frame_step: keep every ``frame_step``-th frame.
        depth_scale: depth PNG units per metre.
        label_map: what ``label-filt`` holds: ``scannetv2-labels.combined.tsv`` or a
            lookup array (ScanNet ids), ``"nyu40"``, or ``None`` to find out from the
            scan (:mod:`fapc.data.scannet_labels`). ``has_labels`` is False when the
            scan has no label images or their ids cannot be told; ``labels_reason``
            says which, and what to pass. ``scannet_frames_25k`` label images hold
            NYU40 ids: ``None`` or ``"nyu40"``, and a map of ScanNet ids is refused.
    """

    # the poses' conventions (fapc.geometry.frames): OpenCV camera axes, world +z up
    camera_axes = "opencv"
    world_up = (0.0, 0.0, 1.0)

    def __init__(
        self,
        root: str | Path,
        *,
        max_frames: int | None = None,
        frame_step: int = 1,
        depth_scale: float = 1000.0,
        label_map: LabelMap = None,
    ) -> None:
        self.root = Path(root)
        if frame_step < 1:
            raise ValueError(f"frame_step must be >= 1, got {frame_step}")
        if max_frames is not None and max_frames < 0:
            raise ValueError(f"max_frames must be >= 0, got {max_frames}")
        if not depth_scale > 0:
            raise ValueError(f"depth_scale must be positive, got {depth_scale}")
        for sub in ("color", "depth", "pose"):
            if not (self.root / sub).is_dir():
                raise DatasetError(f"not a ScanNet scan: no {sub}/ folder", path=self.root)
        self._layout = scan_layout(self.root)
        self.layout = self._layout.name  # "SensReader export" or "scannet_frames_25k"
        self.name = self.root.name
        self.depth_scale = float(depth_scale)
        kept = _frame_stems(self.root / "depth")[::frame_step][:max_frames]
        self.numbers = [number for number, _ in kept]  # frame numbers, ascending
        self._stems = {number: stem for number, stem in kept}  # their files' names
        if not self.numbers:
            raise DatasetError("no frames kept: max_frames is 0" if max_frames == 0
                               else "no depth/N.png frames", path=self.root / "depth")
        self.intrinsics = self._read_intrinsics()
        self.label_ids = resolve_label_ids(
            self.root, label_map, folder=self._layout.labels,
            nyu40_layout=self.layout if self._layout.nyu40_labels else None,
        )
        self.has_labels = self.label_ids.usable
        self.labels_reason = self.label_ids.reason  # why has_labels is what it is
        self.has_instances = (self.root / self._layout.instances).is_dir()
        self._poses = [self._read_pose(n) for n in self.numbers]
        self._invalid = [i for i, pose in enumerate(self._poses) if pose is None]
        warn_invalid_poses(str(self.root), self._invalid, len(self.numbers), [
            f"pose/{self._stems[self.numbers[i]]}.txt" for i in self._invalid])

    def _path(self, sub: str, number: int, ext: str) -> Path:
        return self.root / sub / f"{self._stems[number]}{ext}"

    def _read_intrinsics(self) -> Intrinsics:
        first = self.numbers[0]
        h, w = io.read_gray16(self._path("depth", first, ".png"), first, "depth").shape
        depth_k = self.root / self._layout.depth_intrinsics
        if depth_k.is_file():
            return Intrinsics.from_matrix(parse_matrix_text(depth_k, None, "intrinsic"), w, h)
        color_k = self.root / self._layout.color_intrinsics
        if not color_k.is_file():
            raise DatasetError(f"{self._layout.depth_intrinsics} and "
                               f"{self._layout.color_intrinsics} are missing ({self.layout})",
                               path=self.root)
        ch, cw = self._read_color(first).shape[:2]
        k = parse_matrix_text(color_k, None, "intrinsic")
        # a camera's principal point lies near its image's centre; one in the outer 30%
        # is that of another resolution (640x480 intrinsics put it at 0.25 of 1296x968,
        # inside the image: scaled again, every ray would be wrong)
        if not (0.3 < k[0, 2] / cw < 0.7 and 0.3 < k[1, 2] / ch < 0.7):
            raise DatasetError(
                f"principal point ({k[0, 2]:g}, {k[1, 2]:g}) is far from the centre of the "
                f"{cw}x{ch} colour images: these intrinsics are for another resolution; add "
                f"{self._layout.depth_intrinsics}", path=color_k,
            )
        return Intrinsics.from_matrix(k, cw, ch).scaled(w, h)

    def _read_pose(self, number: int) -> np.ndarray | None:
        return usable_pose(parse_matrix_text(self._path("pose", number, ".txt"), number, "pose"))

    def _read_color(self, number: int) -> np.ndarray:
        path = self._path("color", number, ".jpg")
        if not path.is_file() and self._path("color", number, ".png").is_file():
            path = self._path("color", number, ".png")
        return io.read_color(path, number)

    def _read_ids(self, sub: str, number: int, what: str) -> np.ndarray:
        image = io.read_gray16(self._path(sub, number, ".png"), number, what)
        return io.resize_nearest(image, self.intrinsics.width, self.intrinsics.height)

    def _read_labels(self, number: int) -> np.ndarray:
        raw = self._read_ids(self._layout.labels, number, "label")  # (H, W) uint16
        return self.label_ids.to_nyu40(raw)

    def invalid_pose_indices(self) -> list[int]:
        """Positions of frames whose pose file is ``-inf``/NaN or not rigid."""
        return list(self._invalid)

    def __len__(self) -> int:
        return len(self.numbers)

    def __getitem__(self, i: int) -> Frame:
        j = check_position(i, len(self), self.name)
        number = self.numbers[j]
        w, h = self.intrinsics.width, self.intrinsics.height
        raw = io.read_gray16(self._path("depth", number, ".png"), number, "depth")
        if raw.shape != (h, w):
            raise DatasetError(f"depth is {raw.shape[1]}x{raw.shape[0]}, expected {w}x{h}",
                               path=self._path("depth", number, ".png"), frame=number)
        color = io.resize_color(self._read_color(number), w, h)
        label = self._read_labels(number) if self.has_labels else None
        instance = (self._read_ids(self._layout.instances, number, "instance")
                    if self.has_instances else None)
        return Frame(
            color=color,
            depth=raw.astype(np.float32) / np.float32(self.depth_scale),
            intrinsics=self.intrinsics,
            pose=self._poses[j],
            timestamp=number / SCANNET_FPS,
            index=number,
            label=label,
            instance=instance,
        )

    def __iter__(self) -> Iterator[Frame]:
        for j in range(len(self)):
            yield self[j]


_WRITER_MARK_TEXT = json.dumps({
    "label_ids": "nyu40",
    "note": "label-filt/ holds NYU40 ids (written by fapc.data.scannet.ScanNetWriter)",
}, indent=1) + "\n"


def _matrix_text(m: np.ndarray) -> str:
    return "\n".join(" ".join(f"{v:.9g}" for v in row) for row in m) + "\n"


class ScanNetWriter:
    """Writes frames into a ScanNet exported layout that :class:`ScanNetReader` reads back.

    Colour is written at the depth resolution, so ``intrinsic_color.txt`` equals
    ``intrinsic_depth.txt``. Intrinsic files are written on construction. Frame labels
    are NYU40 ids, so with the first label image ``fapc-labels.json`` records that
    ``label-filt`` holds NYU40 ids, and the reader reads them back as such.

    Args:
        root: the scan folder to create (parents included); existing frames are overwritten.
        intrinsics: the depth camera of every frame written.
        jpeg_quality: 0..100 for ``color/N.jpg``.
        depth_scale: depth PNG units per metre (1000 = millimetres, as ScanNet).
    """

    def __init__(
        self,
        root: str | Path,
        intrinsics: Intrinsics,
        *,
        jpeg_quality: int = 95,
        depth_scale: float = 1000.0,
    ) -> None:
        if not 0 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 0..100, got {jpeg_quality}")
        if not depth_scale > 0:
            raise ValueError(f"depth_scale must be positive, got {depth_scale}")
        self.root = Path(root)
        self.intrinsics = intrinsics
        self.jpeg_quality = int(jpeg_quality)
        self.depth_scale = float(depth_scale)
        self.count = 0
        self._marked = False  # WRITER_MARK written
        for sub in ("color", "depth", "pose", "intrinsic"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        k = np.eye(4)
        k[:3, :3] = intrinsics.matrix
        for name, m in (("intrinsic_depth", k), ("intrinsic_color", k),
                        ("extrinsic_depth", np.eye(4)), ("extrinsic_color", np.eye(4))):
            (self.root / "intrinsic" / f"{name}.txt").write_text(_matrix_text(m))

    def _depth_units(self, frame: Frame) -> np.ndarray:
        units = np.rint(frame.depth.astype(np.float64) * self.depth_scale)
        if units.max(initial=0) > np.iinfo(np.uint16).max:
            raise ValueError(
                f"depth of frame {frame.index} exceeds {65535 / self.depth_scale:.3f} m, "
                "the range of a uint16 PNG at this depth_scale"
            )
        return units.astype(np.uint16)

    def write(self, frame: Frame) -> None:
        """Write ``frame`` as frame number ``frame.index``."""
        frame.validate()
        if frame.intrinsics != self.intrinsics:
            raise ValueError(f"frame {frame.index} intrinsics differ from the writer's")
        if frame.index < 0:
            raise ValueError(f"frame index must be >= 0, got {frame.index}")
        n = frame.index
        files = {
            self.root / "color" / f"{n}.jpg": io.encode_color(frame.color, ".jpg",
                                                              self.jpeg_quality),
            self.root / "depth" / f"{n}.png": io.encode_png16(self._depth_units(frame)),
        }
        for sub, image in (("label-filt", frame.label), ("instance-filt", frame.instance)):
            if image is not None:
                if image.min(initial=0) < 0 or image.max(initial=0) > 65535:
                    raise ValueError(f"{sub} ids of frame {n} must lie in 0..65535 (uint16 PNG)")
                (self.root / sub).mkdir(exist_ok=True)
                files[self.root / sub / f"{n}.png"] = io.encode_png16(image)
        if frame.label is not None and not self._marked:
            files[self.root / WRITER_MARK] = _WRITER_MARK_TEXT.encode()
            self._marked = True
        for path, data in files.items():
            path.write_bytes(data)
        pose = np.full((4, 4), -np.inf) if frame.pose is None else frame.pose
        (self.root / "pose" / f"{n}.txt").write_text(_matrix_text(pose))
        self.count += 1

    def close(self) -> None:
        """Nothing is buffered; kept so the writer reads like a file."""

    def __enter__(self) -> ScanNetWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
