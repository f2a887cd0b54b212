import numpy as np
import pytest

from fapc.data import Frame, Intrinsics
from fapc.geometry import backproject, project


def _frame(**kw):
    h, w = 4, 6
    args = dict(
        color=np.zeros((h, w, 3), np.uint8),
        depth=np.ones((h, w), np.float32),
        intrinsics=Intrinsics(5.0, 5.0, 2.5, 1.5, w, h),
        pose=np.eye(4),
    )
    args.update(kw)
    return Frame(**args)


def test_valid_frame_passes():
    _frame().validate()


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"depth": np.ones((4, 6), np.float64)}, "depth"),
        ({"color": np.zeros((4, 5, 3), np.uint8)}, "color"),
        ({"pose": np.full((4, 4), np.nan)}, "pose"),
        ({"pose": np.diag([2.0, 1, 1, 1])}, "rigid"),
        ({"depth": np.full((4, 6), -1, np.float32)}, "depth"),
        ({"intrinsics": Intrinsics(5, 5, 2, 2, 8, 8)}, "intrinsics"),
    ],
)
def test_malformed_frames_name_the_field(kw, field):
    with pytest.raises(ValueError, match=field):
        _frame(**kw).validate()


def test_intrinsics_reject_bad_values():
    with pytest.raises(ValueError, match="focal"):
        Intrinsics(0, 1, 0, 0, 4, 4)
    with pytest.raises(ValueError, match="fx"):
        Intrinsics(float("nan"), 1, 0, 0, 4, 4)


def test_scaled_intrinsics_keep_rays():
    k = Intrinsics(500.0, 480.0, 319.5, 239.5, 640, 480)
    half = k.scaled(320, 240)
    assert half.fx == 250 and half.cx == pytest.approx(159.5)


def test_backproject_then_project_returns_the_pixels():
    rng = np.random.default_rng(0)
    k = Intrinsics(100.0, 100.0, 31.5, 23.5, 64, 48)
    depth = rng.uniform(0.5, 4.0, (48, 64)).astype(np.float32)
    angle = 0.3
    pose = np.eye(4)
    c, s = np.cos(angle), np.sin(angle)
    pose[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    pose[:3, 3] = [1.0, -2.0, 0.5]
    lifted = backproject(depth, k, pose)
    seen = project(lifted.points, k, pose)
    assert seen.visible.all()
    assert np.array_equal(seen.rows, lifted.rows) and np.array_equal(seen.cols, lifted.cols)
    np.testing.assert_allclose(seen.depth, depth.reshape(-1), rtol=1e-5)


def test_rotate_is_the_matrix_product():
    from fapc.geometry.backproject import rotate

    rng = np.random.default_rng(1)
    points = rng.normal(size=(1000, 3)).astype(np.float32)
    rot = rng.normal(size=(3, 3))
    got = rotate(points, rot)
    assert got.shape == (1000, 3) and got.dtype == np.float64
    np.testing.assert_allclose(got, points.astype(np.float64) @ rot.T, rtol=1e-12, atol=1e-12)
    assert rotate(points[:0], rot).shape == (0, 3)
