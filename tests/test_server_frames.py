"""Pose conventions through the real service: the SessionConfig settings, their checks, the
world frame in SessionInfo, and labels that hold in an AR client's own frames."""

from __future__ import annotations

import grpc
import numpy as np
import pytest
from _servers import POINTS, get_map, new_session, request, serving, stream

from fapc.client import session_config
from fapc.data.synthetic import SyntheticScan
from fapc.v1 import service_pb2 as pb
from fapc.v1 import types_pb2 as tpb

W, H = 160, 120
GL = np.diag([1.0, -1.0, -1.0, 1.0])
# an ARKit-like world: y up, the origin 1.4 m above the floor, yawed
Z_TO_Y = np.array([[1.0, 0, 0, 0.7], [0, 0, 1.0, -1.4], [0, -1.0, 0, -2.1], [0, 0, 0, 1]])


@pytest.fixture(scope="module")
def scan():
    return SyntheticScan(10_002, num_frames=5, width=W, height=H)


@pytest.mark.parametrize(("fields", "named"), [
    ({"world_up": tpb.Vector3()}, "world_up"),
    ({"world_up": tpb.Vector3(x=float("nan"), z=1)}, "world_up"),
    ({"world_up": tpb.Vector3(y=float("inf"))}, "world_up"),
    ({"camera_axes": 7}, "camera_axes"),
    ({"floor_height": float("nan")}, "floor_height"),
    ({"floor_height": float("-inf")}, "floor_height"),
])
async def test_bad_conventions_are_refused_naming_the_field(model, scan, fields, named):
    async with serving(model) as s:
        cfg = session_config(scan.intrinsics)
        for name, value in fields.items():
            if isinstance(value, tpb.Vector3):
                getattr(cfg, name).CopyFrom(value)
            else:
                setattr(cfg, name, value)
        with pytest.raises(grpc.aio.AioRpcError) as err:
            await s.stub.CreateSession(cfg)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert named in err.value.details()
        assert (await s.stub.ListSessions(pb.ListSessionsRequest())).sessions == []


async def test_the_effective_config_states_the_conventions(model, scan):
    async with serving(model) as s:
        plain = await s.stub.CreateSession(session_config(scan.intrinsics))
        assert plain.config.camera_axes == tpb.CAMERA_AXES_OPENCV
        assert not plain.config.HasField("world_up")  # estimated
        assert not plain.config.HasField("floor_height")
        given = await s.stub.CreateSession(session_config(
            scan.intrinsics, camera_axes="opengl", world_up=(0, 2, 0), floor_height=-1.4))
        c = given.config
        assert c.camera_axes == tpb.CAMERA_AXES_OPENGL
        assert (c.world_up.x, c.world_up.y, c.world_up.z) == (0.0, 1.0, 0.0)  # normalised
        assert c.floor_height == -1.4


async def labelled_map(s, scan, poses, **conventions):
    sid = await new_session(s.stub, scan, points_per_frame=POINTS, **conventions)
    reqs = [request(f.with_pose(p), sid) for f, p in zip(scan, poses, strict=True)]
    results, error = await stream(s.stub, sid, reqs)
    assert error is None and all(r.status == pb.FRAME_STATUS_PROCESSED for r in results)
    info = await s.stub.GetSession(pb.SessionRef(session_id=sid))
    return await get_map(s.stub, sid), info


@pytest.mark.parametrize("up_given", [True, False])
async def test_an_ar_client_in_its_own_frames_gets_the_same_labels(model, scan, up_given):
    """ARKit conventions (y-up world away from the floor, OpenGL camera axes), declared:
    the map's labels equal the canonical session's, its points come back in the client's
    world, and SessionInfo says which up and floor the session found or was given."""
    canonical = [f.pose for f in scan]
    arkit = [Z_TO_Y @ p @ GL for p in canonical]
    async with serving(model) as s:
        ref, ref_info = await labelled_map(s, scan, canonical,
                                           world_up=(0, 0, 1) if up_given else None)
        got, info = await labelled_map(s, scan, arkit, camera_axes="opengl",
                                       world_up=(0, 1, 0) if up_given else None)
    assert len(got["labels"]) == len(ref["labels"]) > 1000
    assert np.mean(got["labels"] == ref["labels"]) >= 0.99
    xyz = got["xyz"].reshape(-1, 3).astype(np.float64)
    inv = np.linalg.inv(Z_TO_Y)
    np.testing.assert_allclose(xyz @ inv[:3, :3].T + inv[:3, 3], ref["xyz"].reshape(-1, 3),
                               atol=1e-4)
    w = info.world
    source = tpb.WORLD_SOURCE_GIVEN if up_given else tpb.WORLD_SOURCE_ESTIMATED
    assert w.up_source == source
    assert w.up_fixed or not up_given  # a given up is fixed from the start
    np.testing.assert_allclose([w.up.x, w.up.y, w.up.z], [0, 1, 0], atol=0.03)
    assert w.floor_source == tpb.WORLD_SOURCE_ESTIMATED
    assert w.floor_height == pytest.approx(-1.4, abs=0.05)  # the synthetic floor, y = -1.4
    assert ref_info.world.floor_height == pytest.approx(0.0, abs=0.05)
