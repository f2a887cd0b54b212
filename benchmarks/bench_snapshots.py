"""What a session snapshot costs, against the frame step it sits beside.

    python benchmarks/bench_snapshots.py           # 320x240, maps after 10/30/60 frames
    python benchmarks/bench_snapshots.py --quick   # after 5/15 frames

One session's pipeline (server defaults: 4096 points per frame; the shipped weights
when present, else the untrained network) steps a synthetic 320x240 scan. At each map
size it measures, best of 3: the frame step (the baseline, in the same run: the best of
the 3 frames before), taking the
snapshot (``state_bytes`` + blob with sha256), writing it to a ``LocalDirStore`` (temp
file, fsync, rename) and to a Redis (``FAPC_TEST_REDIS_URL`` or a private
``redis-server`` on a free port, when installed), and resuming (read, verify, restore
the segmenter). Ratios are against the step: a snapshot every N frames adds
(take + write) / N to the mean frame time.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

from fapc.data.synthetic import SyntheticScan
from fapc.pipeline import OnlineSegmenter, SegmenterConfig
from fapc.server.app import load_model
from fapc.server.config import ModelSettings
from fapc.server.embedded import shipped_weights_present
from fapc.server.resume import restored_session
from fapc.server.session import Session
from fapc.server.snapshot_redis import RedisStore
from fapc.server.snapshots import LocalDirStore, decode_snapshot, encode_snapshot
from fapc.v1 import service_pb2 as pb
from fapc.wire import intrinsics_to_pb

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _redis import spawn_redis

WIDTH, HEIGHT, POINTS = 320, 240, 4096


def best_ms(fn: Callable[[], object], repeat: int = 3) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000.0)
    return min(times)


def private_redis(folder: Path) -> tuple[str, subprocess.Popen | None]:
    """``FAPC_TEST_REDIS_URL``, else a private redis-server (the tests' own), else none:
    (its URL or "", its process or None)."""
    url = os.environ.get("FAPC_TEST_REDIS_URL")
    binary = shutil.which("redis-server")
    if url or binary is None:
        return url or "", None
    started = spawn_redis(binary, folder, wait_s=10.0)
    if started is None:
        return "", None
    proc, url = started
    return url, proc


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="smaller maps (5 and 15 frames)")
    args = p.parse_args()
    checkpoints = (5, 15) if args.quick else (10, 30, 60)
    torch.set_num_threads(max(1, (os.cpu_count() or 1)))
    settings = ModelSettings(weights="" if shipped_weights_present() else "untrained")
    model, name = load_model(settings)
    scan = SyntheticScan(1, num_frames=max(checkpoints) + 3, width=WIDTH, height=HEIGHT)
    seg = OnlineSegmenter(SegmenterConfig(points_per_frame=POINTS, intrinsics=scan.intrinsics),
                          model=model)
    config = pb.SessionConfig(model=name, points_per_frame=POINTS,
                              intrinsics=intrinsics_to_pb(scan.intrinsics))
    session = Session(id="bench", config=config, intrinsics=scan.intrinsics, segmenter=seg)
    folder = Path(tempfile.mkdtemp(prefix="fapc-bench-snap-"))
    redis_url, redis_proc = private_redis(folder)
    local = LocalDirStore(folder / "store")
    redis = RedisStore(redis_url) if redis_url else None
    # writes are fenced by the session's ownership epoch: claim it as CreateSession does
    epoch = local.claim("bench")
    redis_epoch = redis.claim("bench") if redis else 0
    print(f"model {name}; {WIDTH}x{HEIGHT}, {POINTS} points/frame; "
          f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}; {platform.platform()}; "
          f"redis: {redis_url or 'none'}")
    head = (f"{'frames':>6} {'points':>8} {'MB':>6} {'B/pt':>5} {'step ms':>8} "
            f"{'take ms':>8} {'dir put':>8} {'redis put':>9} {'resume':>7} "
            f"{'take+dir / step':>15}")
    print(head)
    frames, steps = iter(scan), []
    try:
        for done in range(1, max(checkpoints) + 1):
            frame = next(frames)
            steps.append(best_ms(lambda f=frame: seg.step(f), repeat=1))
            if done not in checkpoints:
                continue
            step = min(steps[-3:])  # best of the last 3 frames (the first ones compile)
            blob = encode_snapshot(session.state_snapshot())
            take = best_ms(lambda: encode_snapshot(session.state_snapshot()))
            put = best_ms(lambda b=blob: local.put("bench", b, epoch))
            rput = (best_ms(lambda b=blob: redis.put("bench", b, redis_epoch)) if redis
                    else float("nan"))
            resume = best_ms(lambda: restored_session(
                decode_snapshot(local.get("bench"), "bench"), model, name))
            n = seg.num_points
            print(f"{done:>6} {n:>8} {len(blob) / 1e6:>6.1f} {len(blob) / n:>5.0f} "
                  f"{step:>8.1f} {take:>8.1f} {put:>8.1f} {rput:>9.1f} {resume:>7.1f} "
                  f"{(take + put) / step:>15.2f}")
    finally:
        if redis_proc is not None:
            redis_proc.terminate()
        shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    main()
