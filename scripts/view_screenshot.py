"""The docs' picture of the Rerun view (docs/images/view_demo.png), from a recording:

    fapc demo --rerun --save demo.rrd
    python scripts/view_screenshot.py demo.rrd docs/images/view_demo.png

A headless Rerun viewer (Vulkan; Mesa's software rasteriser does) opens the recording,
its time cursor is put on the last frame, paused, and the window is saved once the
start-up notices have faded; the PNG is then cut to 256 colours (a quarter the bytes).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import rerun as rr
from PIL import Image

FADE_S = 12.0  # the viewer's start-up notices fade within this


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("recording", type=Path)
    parser.add_argument("png", type=Path)
    parser.add_argument("--frame", type=int, default=None, help="default: the last")
    parser.add_argument("--size", default="1400x900")
    args = parser.parse_args()
    frame = args.frame
    if frame is None:
        store = rr.chunk.RrdReader(args.recording).store()
        frame = max(v for c in store.stream().to_chunks() if "frame" in c.timeline_names
                    for v in c.to_record_batch().column("frame").to_pylist())
    viewer = rr.Viewer.spawn(headless=True, port=9877, hide_welcome_screen=True,
                             extra_args=["--renderer", "vulkan", "--window-size", args.size])
    try:
        viewer.open(str(args.recording.resolve()))
        time.sleep(3.0)  # loaded
        viewer.set_time("frame", sequence=frame, play_state="paused")
        time.sleep(FADE_S)
        viewer.save_screenshot(str(args.png.resolve()))
    finally:
        viewer.quit()
    Image.open(args.png).convert("RGB").quantize(256).save(args.png, optimize=True)
    print(f"wrote {args.png} (frame {frame})")


if __name__ == "__main__":
    main()
