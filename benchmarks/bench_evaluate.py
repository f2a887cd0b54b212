"""Benchmark of ``fapc evaluate --jobs``: the same evaluation serial and in worker processes.

    python benchmarks/bench_evaluate.py [--scans 12] [--frames 20] [--jobs N] [--json OUT]

Runs ``fapc evaluate`` on held-out synthetic scans (seeds 10000..) as a user would, in a
subprocess: once serially with 1 torch thread, then with ``--jobs N`` (default: one per
CPU) and 1 thread per worker, in the same run. Prints the wall time of each, the speed-up
against the serial baseline, and whether every figure apart from the timings is the same.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TIMINGS = ("ms_per_frame", "stage_ms_per_frame")


def run_evaluate(scans: int, frames: int, jobs: int, out: Path) -> float:
    """Wall seconds of one ``fapc evaluate`` run writing its report to ``out``."""
    argv = [sys.executable, "-m", "fapc.cli", "evaluate", "--synthetic", str(scans),
            "--frames", str(frames), "--threads", "1", "--jobs", str(jobs), "--json", str(out)]
    t = time.perf_counter()
    proc = subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    seconds = time.perf_counter() - t
    if proc.returncode:
        sys.stderr.write(proc.stderr)
        raise SystemExit(f"fapc evaluate --jobs {jobs} failed with exit status {proc.returncode}")
    return seconds


def figures(report: dict) -> dict:
    """The report without its timings."""
    return {name: {k: v for k, v in row.items() if k not in TIMINGS}
            for name, row in report["variants"].items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=12)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        serial_json, jobs_json = Path(tmp) / "serial.json", Path(tmp) / "jobs.json"
        serial = run_evaluate(args.scans, args.frames, 1, serial_json)
        parallel = run_evaluate(args.scans, args.frames, args.jobs, jobs_json)
        a, b = (json.loads(p.read_text()) for p in (serial_json, jobs_json))
    same = figures(a) == figures(b) and a["comparisons"] == b["comparisons"]
    miou = a["variants"]["full"]["online_2d"]["mean_iou_gt_classes"]
    print(f"fapc evaluate, {args.scans} synthetic scans x {args.frames} frames at 320x240, "
          f"1 torch thread per process; load average {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} CPUs")
    print(f"{'run':<10} {'wall s':>8} {'s/scan':>7} {'ms/frame':>9} {'speed-up':>9}")
    for name, seconds, report in (("serial", serial, a), (f"--jobs {args.jobs}", parallel, b)):
        print(f"{name:<10} {seconds:>8.1f} {seconds / args.scans:>7.2f} "
              f"{report['variants']['full']['ms_per_frame']:>9.1f} {serial / seconds:>8.2f}x")
    print(f"figures identical apart from timings: {'yes' if same else 'NO'} "
          f"(2D online mIoU {miou:.4f})")
    if args.json:
        args.json.write_text(json.dumps({"scans": args.scans, "frames": args.frames,
                                         "jobs": args.jobs, "serial_s": serial,
                                         "jobs_s": parallel, "identical": same}, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
