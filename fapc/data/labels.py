"""NYU40 ids, the 20 ScanNet benchmark classes, and their colours.

Ground-truth label images (``Frame.label``) hold NYU40 ids, 0 = unlabelled; the readers
bring a dataset's own ids to them (ScanNet's ``label-filt`` images hold ScanNet category
ids, not NYU40 ids: :mod:`fapc.data.scannet_labels`). The networks predict one of the 20
benchmark classes, indexed 0..19 in the order of :data:`SCANNET20_NYU40_IDS`; every other
NYU40 id maps to :data:`IGNORE` (255).
"""

from __future__ import annotations

import numpy as np

IGNORE = 255  # class index of pixels/points excluded from loss and metrics

NUM_CLASSES = 20

# NYU40 ids of the ScanNet benchmark classes, in class-index order.
SCANNET20_NYU40_IDS: tuple[int, ...] = (
    1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39,
)

CLASS_NAMES: tuple[str, ...] = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window",
    "bookshelf", "picture", "counter", "desk", "curtain", "refrigerator",
    "shower curtain", "toilet", "sink", "bathtub", "otherfurniture",
)

# NYU40 ids by name (the subset the synthetic generator renders, plus a few others).
NYU40 = {
    "wall": 1, "floor": 2, "cabinet": 3, "bed": 4, "chair": 5, "sofa": 6, "table": 7,
    "door": 8, "window": 9, "bookshelf": 10, "picture": 11, "counter": 12, "blinds": 13,
    "desk": 14, "shelves": 15, "curtain": 16, "dresser": 17, "pillow": 18, "mirror": 19,
    "floor mat": 20, "clothes": 21, "ceiling": 22, "books": 23, "refrigerator": 24,
    "television": 25, "paper": 26, "towel": 27, "shower curtain": 28, "box": 29,
    "whiteboard": 30, "person": 31, "night stand": 32, "toilet": 33, "sink": 34,
    "lamp": 35, "bathtub": 36, "bag": 37, "otherstructure": 38, "otherfurniture": 39,
    "otherprop": 40,
}

# NYU40 ids outside the 20 benchmark classes (ScanNet's "no label" there): monitors and
# other props, lamps, boxes, bags, people, books, pillows, ceilings ... Training may
# teach the model to be unsure on them (``schedule.outlier_weight``).
OUTSIDE_NYU40_IDS: tuple[int, ...] = tuple(
    i for i in range(1, 41) if i not in SCANNET20_NYU40_IDS)
# the objects among them, as evaluation reports them: every outside id but the ceiling,
# a room's shell that is one large plane and would outweigh every object
OUTSIDE_OBJECT_NYU40_IDS: tuple[int, ...] = tuple(
    i for i in OUTSIDE_NYU40_IDS if i != 22)
NYU40_NAMES: dict[int, str] = {}  # NYU40 id -> name, filled below from NYU40

# ScanNet's benchmark colours, RGB, per class index.
PALETTE = np.array(
    [
        (174, 199, 232), (152, 223, 138), (31, 119, 180), (255, 187, 120), (188, 189, 34),
        (140, 86, 75), (255, 152, 150), (214, 39, 40), (197, 176, 213), (148, 103, 189),
        (196, 156, 148), (23, 190, 207), (247, 182, 210), (219, 219, 141), (255, 127, 14),
        (158, 218, 229), (44, 160, 44), (112, 128, 144), (227, 119, 194), (82, 84, 163),
    ],
    dtype=np.uint8,
)
IGNORE_COLOR = np.array((0, 0, 0), dtype=np.uint8)

NYU40_NAMES.update({v: k for k, v in NYU40.items()})

_NYU40_TO_CLASS = np.full(65536, IGNORE, dtype=np.uint8)
for _index, _nyu in enumerate(SCANNET20_NYU40_IDS):
    _NYU40_TO_CLASS[_nyu] = _index
_NYU40_TO_CLASS.flags.writeable = False


def nyu40_to_class(nyu40: np.ndarray) -> np.ndarray:
    """Map NYU40 ids to benchmark class indices.

    Args:
        nyu40: (...) integer array of NYU40 ids (0 = unlabelled).
    Returns:
        (...) uint8 class indices in 0..19, or ``IGNORE`` (255).
    """
    nyu40 = np.asarray(nyu40)
    if nyu40.size and (nyu40.min() < 0 or nyu40.max() > 65535):
        raise ValueError("nyu40 ids must lie in 0..65535")
    return _NYU40_TO_CLASS[nyu40.astype(np.int64, copy=False)]


def is_outside(nyu40: np.ndarray, objects_only: bool = False) -> np.ndarray:
    """(...) NYU40 ids -> (...) bool: a labelled id outside the 20 benchmark classes
    (:data:`OUTSIDE_NYU40_IDS`; ``objects_only``: :data:`OUTSIDE_OBJECT_NYU40_IDS`)."""
    ids = OUTSIDE_OBJECT_NYU40_IDS if objects_only else OUTSIDE_NYU40_IDS
    return np.isin(np.asarray(nyu40), ids)


def class_to_nyu40(classes: np.ndarray) -> np.ndarray:
    """Inverse of :func:`nyu40_to_class`.

    (...) class indices -> (...) uint16 NYU40 ids, 0 for IGNORE.
    """
    lut = np.zeros(256, dtype=np.uint16)
    lut[: NUM_CLASSES] = SCANNET20_NYU40_IDS
    return lut[np.asarray(classes).astype(np.int64) & 0xFF]


def colorize(classes: np.ndarray) -> np.ndarray:
    """(...) class indices -> (..., 3) uint8 RGB with the benchmark palette, black for IGNORE."""
    lut = np.zeros((256, 3), dtype=np.uint8)
    lut[: NUM_CLASSES] = PALETTE
    lut[IGNORE] = IGNORE_COLOR
    return lut[np.asarray(classes).astype(np.int64) & 0xFF]
