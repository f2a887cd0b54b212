"""What a hostile client can learn or cost others (issue 20), on one in-process server.

    python benchmarks/bench_hostile.py            # ~1 minute on a 2-core machine
    python benchmarks/bench_hostile.py --quick    # fewer calls

1. Probing ids through ResumeSession. Authentication on, a folder snapshot store; alice's
   session of a 320x240 scan snapshotted after 8 frames. Bob calls ResumeSession on
   alice's id and on random ids, alternating, ``--probes`` times each (NOT_FOUND both):
   the medians of the two and their difference. It tells whether the answer's time says
   that an id has a snapshot.
2. GetMap with tiny chunks beside a live session. A victim session streams 160x120 frames
   at 5 FPS (backlog ``latest``) while ``--maps`` GetMap calls with
   ``max_points_per_chunk = 1`` read another session's map (about 10k points) to the end;
   then the same stream alone. The victim's frame latency (median, max) both ways, and the
   chunks each GetMap got.

Run it with another checkout's environment (``/work/main/.venv/bin/python
benchmarks/bench_hostile.py``) to compare releases on the same machine.
"""

from __future__ import annotations

import argparse
import asyncio
import platform
import secrets
import statistics
import tempfile
import time
from pathlib import Path

import grpc
import torch

from fapc.client import frame_request, session_config
from fapc.data.synthetic import SyntheticScan
from fapc.server import MetricsConfig, ServerConfig, WorkersConfig, create_server
from fapc.server.app import load_model
from fapc.server.auth import hash_token
from fapc.server.config import AuthConfig, ModelSettings, SnapshotConfig
from fapc.v1 import service_pb2 as pb
from fapc.v1 import service_pb2_grpc as pb_grpc

ALICE, BOB = "alice-token", "bob-token"
OTHERS, UNKNOWN = "alice's id", "unknown id"


def config(folder: Path) -> ServerConfig:
    principals = folder / "principals.yaml"
    principals.write_text("principals:\n"
                          f"  alice: {{token_sha256: [{hash_token(ALICE)}]}}\n"
                          f"  bob: {{token_sha256: [{hash_token(BOB)}]}}\n")
    return ServerConfig(host="127.0.0.1", port=0, grace_s=1.0, metrics=MetricsConfig(port=-1),
                        workers=WorkersConfig(workers=2, torch_threads=1),
                        auth=AuthConfig(principals_file=str(principals)),
                        snapshots=SnapshotConfig(store="dir", path=str(folder / "snaps"),
                                                 every_frames=8))


def auth(token: str) -> tuple[tuple[str, str], ...]:
    return (("authorization", f"Bearer {token}"),)


async def session_with_map(stub, frames, token: str, **kw) -> str:
    sid = (await stub.CreateSession(session_config(frames[0].intrinsics, **kw),
                                    metadata=auth(token))).session_id
    requests = [frame_request(f, session_id=sid) for f in frames]
    async for _ in stub.StreamFrames(iter(requests), metadata=auth(token)):
        pass
    return sid


async def probe(stub, alices: str, rounds: int) -> dict[str, float]:
    """Median ms of bob's ResumeSession on alice's id and on unknown ids."""
    times: dict[str, list[float]] = {OTHERS: [], UNKNOWN: []}
    for _ in range(rounds):
        for name, sid in ((OTHERS, alices), (UNKNOWN, secrets.token_hex(16))):
            t0 = time.perf_counter()
            try:
                await stub.ResumeSession(pb.SessionRef(session_id=sid), metadata=auth(BOB))
            except grpc.aio.AioRpcError as e:
                assert e.code() == grpc.StatusCode.NOT_FOUND, e
            times[name].append((time.perf_counter() - t0) * 1000.0)
    return {name: statistics.median(ms) for name, ms in times.items()}


async def victim_latency(stub, frames, fps: float) -> list[float]:
    """ms from sending each frame to its result, a session paced at ``fps``."""
    sid = (await stub.CreateSession(session_config(frames[0].intrinsics, backlog="latest"),
                                    metadata=auth(ALICE))).session_id
    sent: dict[int, float] = {}

    async def paced():
        for i, f in enumerate(frames):
            sent[i] = time.perf_counter()
            yield frame_request(f, session_id=sid)
            await asyncio.sleep(1.0 / fps)

    return [(time.perf_counter() - sent[r.index]) * 1000.0
            async for r in stub.StreamFrames(paced(), metadata=auth(ALICE))]


async def tiny_maps(stub, sid: str, calls: int) -> list[int]:
    async def one() -> int:
        request = pb.GetMapRequest(session_id=sid, max_points_per_chunk=1)
        return len([c async for c in stub.GetMap(request, metadata=auth(ALICE))])
    return list(await asyncio.gather(*(one() for _ in range(calls))))


async def run(args) -> None:
    model, _ = load_model(ModelSettings(weights="untrained"))
    big = list(SyntheticScan(1, num_frames=8, width=320, height=240))
    small = list(SyntheticScan(2, num_frames=args.frames, width=160, height=120))
    with tempfile.TemporaryDirectory() as folder:
        server, port = await create_server(config(Path(folder)), model=model,
                                           model_name="untrained")
        async with grpc.aio.insecure_channel(f"127.0.0.1:{port}",
                                             options=[("grpc.max_receive_message_length",
                                                       64 << 20)]) as channel:
            stub = pb_grpc.SegmentationServiceStub(channel)
            alices = await session_with_map(stub, big, ALICE, points_per_frame=4096)
            medians = await probe(stub, alices, args.probes)
            mapped = await session_with_map(stub, small[:4], ALICE, points_per_frame=4096)
            alone = await victim_latency(stub, small, args.fps)
            maps = asyncio.ensure_future(tiny_maps(stub, mapped, args.maps))
            beside = await victim_latency(stub, small, args.fps)
            chunks = await maps
        await server.stop(5.0)
    print(f"{platform.node()}, {torch.get_num_threads()} torch threads")
    print(f"ResumeSession by bob ({args.probes} each): " + ", ".join(
        f"{name} {ms:.2f} ms" for name, ms in medians.items())
        + f"; difference {medians[OTHERS] - medians[UNKNOWN]:+.2f} ms")
    print(f"victim frames at {args.fps:g} FPS: alone median {statistics.median(alone):.0f} ms "
          f"max {max(alone):.0f} ms; beside {args.maps} GetMap(max_points_per_chunk=1) "
          f"median {statistics.median(beside):.0f} ms max {max(beside):.0f} ms; "
          f"chunks per GetMap {chunks[0]}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer probes and frames")
    parser.add_argument("--probes", type=int, default=0, help="ResumeSession calls per id kind")
    parser.add_argument("--maps", type=int, default=10, help="GetMap calls beside the victim")
    parser.add_argument("--fps", type=float, default=5.0, help="the victim's frame rate")
    args = parser.parse_args()
    args.probes = args.probes or (100 if args.quick else 400)
    args.frames = 15 if args.quick else 30
    asyncio.run(run(args))


if __name__ == "__main__":
    main()
