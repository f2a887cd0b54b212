"""Opening a scan with the reader of its format (:func:`fapc.data.source.detect_format`).

The readers are imported when a scan of their format is opened, and not by
:mod:`fapc.data.source`, which each of them imports.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from fapc.data.source import FrameSource, detect_format


def open_source(path: str | Path, *, label_map: str | Path | np.ndarray | None = None,
                **options: Any) -> FrameSource:
    """Open the scan at ``path`` with the reader of its format; ``options`` go to the reader.

    ``label_map`` is what a ScanNet export's label images hold (``ScanNetReader``: a
    ``scannetv2-labels.combined.tsv`` path, ``"nyu40"``, or None to find out); the other
    formats carry no label images, so it is not passed to their readers.
    """
    fmt = detect_format(path)
    if fmt == "scannet":
        from fapc.data.scannet import ScanNetReader

        return ScanNetReader(path, label_map=label_map, **options)
    if fmt == "sens":
        from fapc.data.sens import SensReader

        return SensReader(path, **options)
    from fapc.data.tum import TumReader

    return TumReader(path, **options)
