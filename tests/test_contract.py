"""What a client written from proto/ and docs/ alone relies on, through a real server:
map rows and the ids results name, frame counts, confidences that agree, the label
classes, and the standard health proto shipped."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from _servers import get_map, new_session, request, serving, stream
from google.protobuf import descriptor_pb2

from fapc.data.labels import CLASS_NAMES, IGNORE, PALETTE, SCANNET20_NYU40_IDS
from fapc.data.synthetic import SyntheticScan
from fapc.v1 import service_pb2 as pb

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scan():
    return SyntheticScan(5, num_frames=5, width=80, height=60)


@pytest.fixture(scope="module")
def frames(scan):
    return list(scan)


def _ids(result: pb.FrameResult) -> np.ndarray:
    return np.frombuffer(result.point_ids.data, "<i8")


async def test_map_rows_are_the_ids_results_name_and_hold_their_values(model, scan, frames):
    async with serving(model) as s:
        sid = await new_session(s.stub, scan, points_per_frame=1024)
        results, error = await stream(s.stub, sid, [request(f, sid) for f in frames])
        assert error is None
        whole = await get_map(s.stub, sid, per_chunk=1024)  # several chunks, offsets > 0
    assert len(whole["chunks"]) > 1
    np.testing.assert_array_equal(whole["point_ids"], np.arange(whole["labels"].size))
    last = results[-1]  # nothing updated its points since: the map holds its values
    ids = _ids(last)
    np.testing.assert_array_equal(whole["xyz"].reshape(-1, 3)[ids],
                                  np.frombuffer(last.xyz.data, "<f4").reshape(-1, 3))
    np.testing.assert_array_equal(whole["labels"][ids], np.frombuffer(last.labels.data, "u1"))
    # the streamed confidence is the stored one, bit for bit (the map stored float16)
    conf = np.frombuffer(last.confidence.data, "<f4")
    np.testing.assert_array_equal(whole["confidence"][ids], conf)
    assert not np.array_equal(conf.astype(np.float16).astype(np.float32), conf)


async def test_frames_observed_counts_each_frame_once(model, scan, frames):
    """``observations`` counts the pixels fused into a point (several per frame);
    ``frames_observed`` counts the frames, as a client counting result ids would."""
    async with serving(model) as s:
        sid = await new_session(s.stub, scan, points_per_frame=1024)
        results, error = await stream(s.stub, sid, [request(f, sid) for f in frames])
        assert error is None
        whole = await get_map(s.stub, sid)
    counted = Counter(int(i) for r in results for i in _ids(r))
    expected = np.array([counted[i] for i in range(whole["labels"].size)], np.int32)
    np.testing.assert_array_equal(whole["frames_observed"], expected)
    assert whole["frames_observed"].max() <= len(frames)
    assert (whole["observations"] > whole["frames_observed"]).any()  # pixels, not frames


async def test_server_info_names_the_classes_and_their_colours(model):
    async with serving(model) as s:
        info = await s.stub.GetServerInfo(pb.GetServerInfoRequest())
    assert [c.name for c in info.classes] == list(CLASS_NAMES) and len(info.classes) == 20
    assert [c.nyu40_id for c in info.classes] == list(SCANNET20_NYU40_IDS)
    np.testing.assert_array_equal([(c.red, c.green, c.blue) for c in info.classes], PALETTE)
    assert info.no_label == IGNORE == 255


def test_the_shipped_health_proto_is_the_one_the_server_serves(tmp_path):
    """proto/grpc/health/v1/health.proto (for clients in other languages) describes what
    grpcio-health-checking serves: same messages, fields and methods."""
    from grpc_health.v1 import health_pb2
    from grpc_tools import protoc

    out = tmp_path / "health.pb"
    assert protoc.main(["protoc", f"-I{ROOT / 'proto'}", f"--descriptor_set_out={out}",
                        "grpc/health/v1/health.proto"]) == 0
    shipped = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes()).file[0]
    served = descriptor_pb2.FileDescriptorProto()
    health_pb2.DESCRIPTOR.CopyToProto(served)
    for proto in (shipped, served):  # the file's name and language options are not wire
        proto.ClearField("options")
        proto.ClearField("name")  # grpcio-health-checking's is grpc_health/v1/health.proto
        _strip_json_names(proto.message_type)  # protoc adds them, the package's lacks them
    assert shipped == served


def _strip_json_names(messages) -> None:
    for message in messages:
        for field in message.field:
            field.ClearField("json_name")
        _strip_json_names(message.nested_type)
