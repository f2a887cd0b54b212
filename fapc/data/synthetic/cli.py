"""``fapc data synth``: render labelled synthetic scans into ScanNet-layout folders."""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import fields

from fapc.data.synthetic.rooms import ROOM_TYPES
from fapc.data.synthetic.scan import GENERATOR_VERSION, GENERATOR_VERSIONS, write_dataset
from fapc.data.synthetic.sensor import SENSOR_PRESETS, SensorConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenes", type=int, default=10, help="number of scans (1..1000)")
    parser.add_argument("--frames", type=int, default=50, help="frames per scan")
    parser.add_argument("--width", type=int, default=320, help="image width, pixels")
    parser.add_argument("--height", type=int, default=240, help="image height, pixels")
    parser.add_argument("--seed", type=int, default=0,
                        help="set seed: scenes are numbered seed*1000 + i, so sets made with "
                             "different seeds never share a scene")
    parser.add_argument("--out", required=True, help="output folder (one sceneNNNN_00/ per scan)")
    parser.add_argument("--room-types", nargs="+", choices=ROOM_TYPES, default=None,
                        help="room types to cycle through (default: all)")
    parser.add_argument("--ideal-sensor", action="store_true",
                        help="no sensor noise, dropout or pose error (= --sensor ideal)")
    parser.add_argument("--sensor", choices=SENSOR_PRESETS, default="default",
                        help="sensor model: 'default' (what every set so far was made with), "
                        "'harsh' (a consumer RGB-D camera at its worst: quantised depth, "
                        "flying pixels, dark/shiny dropout, exposure, blur, JPEG, "
                        "misregistration) or 'ideal'")
    parser.add_argument("--generator-version", type=int, choices=GENERATOR_VERSIONS,
                        default=GENERATOR_VERSION,
                        help=f"scene generator version (default {GENERATOR_VERSION}, the "
                        "shipped weights' training data): 3 adds objects outside the 20 "
                        "classes (plants, people, bags, boxes, lamps, monitors)")
    parser.add_argument("--jpeg-quality", type=int, default=95, help="colour JPEG quality")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--force", action="store_true",
                        help="replace scene folders that already hold files (without it they "
                        "are refused: stale frames of the old scan would stay)")


def run(args: argparse.Namespace) -> int:
    if args.ideal_sensor and args.sensor not in ("default", "ideal"):
        print(f"fapc data synth: error: --ideal-sensor and --sensor {args.sensor} "
              "contradict each other", file=sys.stderr)
        return 2
    sensor = SensorConfig.preset("ideal" if args.ideal_sensor else args.sensor)
    start = time.perf_counter()
    try:
        paths = write_dataset(
            args.out, args.scenes, args.frames, args.width, args.height, args.seed,
            sensor=sensor, room_types=args.room_types, jpeg_quality=args.jpeg_quality,
            progress=not args.no_progress, force=args.force,
            generator_version=args.generator_version,
        )
    except ValueError as exc:
        print(f"fapc data synth: error: {exc}", file=sys.stderr)
        return 2
    seconds = time.perf_counter() - start
    frames = len(paths) * args.frames
    print(f"wrote {len(paths)} scans, {frames} frames of {args.width}x{args.height} to "
          f"{args.out} in {seconds:.1f} s ({seconds / max(frames, 1) * 1000:.0f} ms/frame)")
    print(f"first {paths[0].name}, last {paths[-1].name}; generator version "
          f"{args.generator_version}; sensor {'ideal' if args.ideal_sensor else args.sensor}: "
          + ", ".join(f"{f.name}={getattr(sensor, f.name)}" for f in fields(sensor)[:3]) + ", ...")
    return 0
