"""The sensor's camera effects (fapc.data.synthetic.camera) and the harsh preset: each
effect against a reference built by hand, and the harsh scans as a frame source."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fapc.data.frame import Intrinsics
from fapc.data.labels import NYU40
from fapc.data.synthetic import SensorConfig, SyntheticScan, camera

OFF = SensorConfig()
HARSH = SensorConfig.harsh()


def test_the_default_sensor_has_no_camera_effect_and_harsh_has_them_all():
    assert not OFF.camera_effects and not SensorConfig.ideal().camera_effects
    assert HARSH.camera_effects
    assert SensorConfig.preset("harsh") == HARSH and SensorConfig.preset("default") == OFF
    with pytest.raises(ValueError, match="sensor must be one of"):
        SensorConfig.preset("kinect")
    for bad in ({"jpeg_quality": 101}, {"flying_pixels": 1.5}, {"dark_level": 0.0},
                {"disparity_step": 0.0}, {"shot_noise": -1.0}):
        with pytest.raises(ValueError, match=f"sensor.{next(iter(bad))}"):
            SensorConfig(**bad)


def test_disparity_quantisation_puts_depth_on_its_lattice_with_steps_growing_as_z2():
    z = np.linspace(0.5, 5.0, 40000, dtype=np.float32)[None]
    q = camera.quantise_disparity(z, HARSH)[0].astype(np.float64)
    fb, step = HARSH.disparity_fb, HARSH.disparity_step
    k = fb / (q * step)  # every reading is fb / (k * step) for an integer k
    np.testing.assert_allclose(k, np.rint(k), atol=1e-3)
    assert np.abs(q - z[0]).max() <= 0.5 * step * 5.0**2 / fb * 1.05
    levels = np.unique(np.round(q, 6))
    gaps = np.diff(levels)
    mids = levels[:-1] + gaps / 2
    np.testing.assert_allclose(gaps, step * mids**2 / fb, rtol=0.02)  # ~7 cm at 5 m
    assert gaps[-1] == pytest.approx(0.07, abs=0.01)
    assert camera.quantise_disparity(np.zeros((2, 2), np.float32), HARSH).max() == 0
    assert camera.quantise_disparity(z, OFF) is z


def two_planes(h=20, w=30):
    depth = np.full((h, w), 3.0, np.float32)
    depth[:, : w // 2] = 1.0
    return depth


def test_flying_pixels_lie_between_the_two_sides_of_an_edge_only():
    depth = two_planes()
    cfg = dataclasses.replace(HARSH, flying_pixels=1.0)
    out = camera.flying_pixels(depth, depth, cfg, np.random.default_rng(0))
    moved = out != depth
    cols = np.flatnonzero(moved.any(axis=0))
    assert set(cols) <= {14, 15} and moved.sum() > 20  # the two columns along the edge
    assert np.all((out[moved] > 1.0) & (out[moved] < 3.0))
    assert np.array_equal(camera.flying_pixels(depth, depth, OFF, None), depth)


def test_dark_and_shiny_surfaces_lose_depth_at_their_rates():
    h, w = 200, 200
    depth = np.full((h, w), 2.0, np.float32)
    color = np.full((h, w, 3), 200, np.uint8)
    color[:100] = 0  # black: dark_dropout
    label = np.full((h, w), NYU40["wall"], np.uint16)
    label[100:, :100] = NYU40["window"]  # glass: shiny_dropout
    out = camera.surface_dropout(depth, color, label, HARSH, np.random.default_rng(1))
    lost = out == 0
    assert lost[:100].mean() == pytest.approx(HARSH.dark_dropout, abs=0.02)
    assert lost[100:, :100].mean() == pytest.approx(HARSH.shiny_dropout, abs=0.03)
    assert not lost[100:, 100:].any()


def test_motion_blur_follows_the_image_motion_and_exposure_stays_in_its_range():
    color = np.zeros((40, 40, 3), np.uint8)
    color[:, 20:] = 200  # a vertical edge
    cfg = dataclasses.replace(HARSH, exposure=0.0, white_balance=0.0)
    draw = camera.draw_scan(cfg, np.random.default_rng(0))
    along = camera.optics(color, cfg, draw, 0.0, (20.0, 0.0)).astype(int)  # moving along x
    across = camera.optics(color, cfg, draw, 0.0, (0.0, 20.0)).astype(int)
    assert np.array_equal(across, color)  # the edge runs along the motion: unchanged
    ramp = along[20, 10:30, 0]
    assert 0 < ramp[7] < ramp[10] < ramp[13] < 200 and np.all(np.diff(ramp) >= 0)
    draw = camera.draw_scan(HARSH, np.random.default_rng(2))
    gains = [camera.exposure_gain(HARSH, draw, t) for t in np.linspace(0, 20, 200)]
    assert 2 ** -HARSH.exposure * 0.99 <= min(gains) < max(gains) <= 2 ** HARSH.exposure * 1.01


def test_misregistration_shifts_colour_against_depth():
    rng = np.random.default_rng(3)
    color = rng.integers(0, 255, (48, 64, 3)).astype(np.uint8)
    cfg = dataclasses.replace(OFF, misregistration_px=20.0)
    draw = camera.ScanDraw(np.ones(3), np.zeros(3), np.array([20.0, 0.0]))  # 2 px at 64
    out = camera.sensor_color(color, cfg, draw, rng)
    np.testing.assert_array_equal(out[:, 2:], color[:, :-2])
    jpeg = camera.sensor_color(color, dataclasses.replace(OFF, jpeg_quality=50),
                               camera.draw_scan(OFF, rng), rng)
    assert 0 < np.abs(jpeg.astype(int) - color).mean() < 60


def test_incidence_from_depth_of_a_tilted_plane():
    intr = Intrinsics(100.0, 100.0, 49.5, 39.5, 100, 80)
    rows, cols = np.mgrid[0:80, 0:100]
    x, y = (cols - intr.cx) / intr.fx, (rows - intr.cy) / intr.fy
    normal = np.array([np.sin(0.6), 0.0, -np.cos(0.6)])  # the plane n . p = -2
    depth = (-2.0 / (normal[0] * x + normal[2])).astype(np.float32)
    cos = camera.incidence_from_depth(depth, intr)
    rays = np.stack([x, y, np.ones_like(x)], -1)
    want = np.abs(rays @ normal) / np.linalg.norm(rays, axis=-1)
    np.testing.assert_allclose(cos[2:-2, 2:-2], want[2:-2, 2:-2], atol=1e-3)


def test_harsh_scans_are_frame_sources_deterministic_and_worse_than_default():
    a = SyntheticScan(10_003, 4, 80, 60, sensor=HARSH)
    b = SyntheticScan(10_003, 4, 80, 60, sensor=HARSH)
    plain = SyntheticScan(10_003, 4, 80, 60)
    for fa, fb, fp in zip(a, b, plain, strict=True):
        fa.validate()
        np.testing.assert_array_equal(fa.depth, fb.depth)
        np.testing.assert_array_equal(fa.color, fb.color)
        np.testing.assert_array_equal(fa.label, fp.label)  # the same scene and path
        np.testing.assert_array_equal(fa.pose, fp.pose)  # the pose noise draws as before
        assert (fa.depth > 0).mean() < (fp.depth > 0).mean()
        assert fa.depth.max() <= HARSH.max_depth * 1.02
