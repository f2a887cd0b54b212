"""The networks: shapes, the point convolution against a loop reference, configs, weights."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fapc.data.frame import Intrinsics
from fapc.model import (
    EncoderConfig,
    FAPCNet,
    FuseNetEncoder,
    FusionAwarePointConv,
    LightEncoder,
    ModelConfig,
    PointConvConfig,
    init_weights,
    load_weights,
    prepare_inputs,
    sample_pixel_features,
    sample_pixel_features_by_depth,
    save_weights,
    uncertainty,
    weights_digest,
)
from fapc.model.hha import hha


def test_fusenet_keeps_resolution_and_fuses_depth():
    torch.manual_seed(0)
    net = init_weights(FuseNetEncoder(out_channels=16, width_mult=1 / 16))
    rgb, depth = torch.randn(2, 3, 36, 50), torch.rand(2, 1, 36, 50)
    for mode in (net.train, net.eval):
        mode()
        out = net(rgb, depth)
        assert out.shape == (2, 16, 36, 50)
        assert (out - net(rgb, depth * 2)).abs().max() > 1e-3  # depth reaches the features


def test_fusenet_paper_size_is_two_vgg16_encoders():
    net = FuseNetEncoder(out_channels=128)
    convs = [m for m in net.rgb_stages.modules() if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 13 and convs[-1].out_channels == 512  # VGG16's 13 conv layers
    assert len([m for m in net.depth_stages.modules() if isinstance(m, torch.nn.Conv2d)]) == 13


def test_light_encoder_half_resolution():
    torch.manual_seed(0)
    net = LightEncoder(out_channels=32).eval()
    out = net(torch.randn(1, 3, 120, 160), torch.rand(1, 1, 120, 160))
    assert out.shape == (1, 32, 60, 80)


def test_prepare_inputs_resizes_and_normalises():
    color = np.full((240, 320, 3), 128, np.uint8)
    depth = np.full((240, 320), 2.0, np.float32)
    config = EncoderConfig(depth_input="depth")
    rgb, d = prepare_inputs(color, depth, config, torch.device("cpu"))
    assert rgb.shape == (1, 3, 120, 160) and d.shape == (1, 1, 120, 160)
    assert torch.allclose(d, torch.tensor(0.5))
    assert abs(float(rgb[0, 0, 0, 0]) - (128 / 255 - 0.485) / 0.229) < 1e-5


@pytest.mark.parametrize("scale", [1, 2])
def test_sample_pixel_features_matches_bilinear_reference(scale):
    torch.manual_seed(0)
    h, w = 6, 8
    fmap = torch.randn(3, h, w)
    rows = np.array([0, 2, 5, 3 * scale]) % (h * scale)
    cols = np.array([0, 7, 3, 5 * scale]) % (w * scale)
    got = sample_pixel_features(fmap, rows, cols, h * scale, w * scale)
    for i, (r, c) in enumerate(zip(rows, cols, strict=True)):
        y = np.clip((r + 0.5) / scale - 0.5, 0, h - 1)  # pixel centre in feature-map pixels
        x = np.clip((c + 0.5) / scale - 0.5, 0, w - 1)
        y0, x0 = int(np.floor(y)), int(np.floor(x))
        y1, x1 = min(y0 + 1, h - 1), min(x0 + 1, w - 1)
        ty, tx = y - y0, x - x0
        want = ((1 - ty) * (1 - tx) * fmap[:, y0, x0] + (1 - ty) * tx * fmap[:, y0, x1]
                + ty * (1 - tx) * fmap[:, y1, x0] + ty * tx * fmap[:, y1, x1])
        torch.testing.assert_close(got[i], want, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("size", [(12, 16), (20, 30)])  # 2x and a non-integer ratio
def test_depth_guided_sampling_is_bilinear_on_a_flat_depth(size):
    torch.manual_seed(1)
    fmap = torch.randn(5, 6, 8)
    height, width = size
    rng = np.random.default_rng(0)
    rows, cols = rng.integers(0, height, 40), rng.integers(0, width, 40)
    depth = np.full(size, 2.0, np.float32)
    depth[0, 0] = 0.0  # a missing reading moves no cell's mean depth
    keep = (rows + cols) > 0
    rows, cols = rows[keep], cols[keep]
    got = sample_pixel_features_by_depth(fmap, rows, cols, depth)
    want = sample_pixel_features(fmap, rows, cols, height, width)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_depth_guided_sampling_keeps_each_side_of_a_depth_edge():
    """A chair edge 1 m away in front of a wall 3 m away: the pixels either side of the
    edge take their own side's features, where the bilinear sample mixes the two."""
    fmap = torch.zeros(2, 4, 8)
    fmap[0, :, :4], fmap[1, :, 4:] = 1.0, 1.0  # channel 0: chair, channel 1: wall
    depth = np.full((8, 16), 3.0, np.float32)
    depth[:, :8] = 1.0
    rows, cols = np.array([3, 3]), np.array([7, 8])  # the last chair and first wall pixel
    bilinear = sample_pixel_features(fmap, rows, cols, 8, 16)
    guided = sample_pixel_features_by_depth(fmap, rows, cols, depth)
    assert float(bilinear[0, 1]) > 0.2 and float(bilinear[1, 0]) > 0.2  # mixed
    torch.testing.assert_close(guided, torch.tensor([[1.0, 0.0], [0.0, 1.0]]),
                               atol=1e-4, rtol=0)


@pytest.mark.parametrize("pixel_depth", [2.4, 2.0, 1.0])
def test_depth_guided_sampling_of_a_pixel_unlike_every_cell_takes_the_nearest(pixel_depth):
    """A thin object (one pixel at 1-2.4 m before a 3 m wall, whose cells average about
    3 m): every cell's weight underflows, and the cell nearest in depth must win, not the
    feature fall to zero."""
    fmap = torch.ones(3, 4, 8)
    fmap[2] = torch.arange(32, dtype=torch.float32).view(4, 8)  # which cell was taken
    depth = np.full((8, 16), 3.0, np.float32)
    depth[:, 9] = 2.9  # the cells of column 4 are nearer than those of column 3 (3 m)
    depth[3, 8] = pixel_depth  # and its own cell, (1, 4), the nearest of all
    got = sample_pixel_features_by_depth(fmap, np.array([3]), np.array([8]), depth)
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got[0, :2], torch.ones(2))
    assert float(got[0, 2]) == pytest.approx(1 * 8 + 4, abs=1e-3)  # row 1, column 4


def test_depth_guided_sampling_of_a_tiny_depth_is_finite():
    fmap = torch.randn(2, 4, 8)
    depth = np.full((8, 16), 1e-45, np.float32)  # min_depth 0 lets such readings through
    got = sample_pixel_features_by_depth(fmap, np.array([3, 0]), np.array([5, 15]), depth)
    want = sample_pixel_features(fmap, np.array([3, 0]), np.array([5, 15]), 8, 16)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def depth_guided_reference(features, rows, cols, depth, sigma=0.02):
    """sample_pixel_features_by_depth as it was written first, in torch (cell means by
    adaptive pooling, weights per corner, softmax, weighted corner sum), but in float64."""
    features = features.double()
    c, h, w = features.shape
    height, width = depth.shape
    d = torch.from_numpy(np.where(np.isfinite(depth), depth, 0).astype(np.float64))
    valid = (d > 0).float()
    total = F.adaptive_avg_pool2d((d * valid).view(1, 1, height, width), (h, w))
    count = F.adaptive_avg_pool2d(valid.view(1, 1, height, width), (h, w))
    cell_depth, cell_valid = (total / count.clamp_min(1e-12)).view(-1), (count > 0).view(-1)
    r, q = torch.from_numpy(rows), torch.from_numpy(cols)
    pixel_depth = d[r, q]
    y, x = (r.double() + 0.5) * (h / height) - 0.5, (q.double() + 0.5) * (w / width) - 0.5
    y0, x0 = y.floor(), x.floor()
    fy, fx = y - y0, x - x0
    tolerance = (sigma * pixel_depth).clamp_min(1e-6)
    logits, cells = [], []
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            cell = (y0.long() + dy).clamp(0, h - 1) * w + (x0.long() + dx).clamp(0, w - 1)
            gap = (cell_depth[cell] - pixel_depth) / tolerance
            near = torch.where(cell_valid[cell], -0.5 * gap * gap,
                               torch.full_like(gap, math.log(1e-3)))
            logits.append(torch.log(wy * wx) + near)
            cells.append(cell)
    weight = torch.softmax(torch.stack(logits, 1), dim=1)  # (P, 4)
    corner = features.reshape(c, h * w)[:, torch.stack(cells, 1)]  # (C, P, 4)
    return (corner * weight.unsqueeze(0)).sum(-1).t().float()


@pytest.mark.parametrize("frame,fmap,pixels", [
    ((8, 16), (4, 8), 0), ((8, 16), (4, 8), 1), ((1, 1), (1, 1), 1), ((5, 7), (5, 7), 12),
    ((20, 30), (6, 8), 50), ((240, 320), (60, 80), 4096), ((7, 9), (3, 4), 40),
    ((6, 10), (12, 20), 30),  # a feature map finer than the frame
])
def test_depth_guided_sampling_matches_the_torch_reference(frame, fmap, pixels):
    """The numba weights and torch gather against the first, all-torch version, on depths
    with holes (0, NaN), edges of 1-3 m and readings along the frame's borders."""
    rng = np.random.default_rng(pixels)
    width = frame[1]
    depth = rng.choice([1.0, 1.02, 2.0, 3.0], size=frame).astype(np.float32)
    depth += rng.normal(0, 0.01, frame).astype(np.float32)
    holes = rng.random(frame) < 0.2
    depth[holes] = rng.choice([0.0, np.nan], size=int(holes.sum()))
    flat = np.flatnonzero(np.isfinite(depth) & (depth > 0))
    flat = rng.choice(flat, min(pixels, flat.size), replace=False) if flat.size else flat[:0]
    rows, cols = flat // width, flat % width
    features = torch.randn(5, *fmap)
    got = sample_pixel_features_by_depth(features, rows, cols, depth)
    assert got.shape == (rows.size, 5)
    torch.testing.assert_close(got, depth_guided_reference(features, rows, cols, depth),
                               atol=1e-5, rtol=1e-5)


def test_depth_guided_sampling_reads_no_inf_reading():
    """+inf (ROS's "too far") is no reading: the cell averages the others, as with a 0."""
    fmap = torch.randn(3, 4, 8)
    depth = np.full((8, 16), 2.0, np.float32)
    depth[0, 0] = 0.0
    inf = depth.copy()
    inf[0, 0] = np.inf
    rows, cols = np.array([0, 1, 5]), np.array([1, 0, 9])
    torch.testing.assert_close(sample_pixel_features_by_depth(fmap, rows, cols, inf),
                               sample_pixel_features_by_depth(fmap, rows, cols, depth))


def test_hha_of_a_floor_seen_from_above():
    intr = Intrinsics(50.0, 50.0, 19.5, 14.5, 40, 30)
    pose = np.eye(4)
    pose[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]  # looking straight down (world -z)
    pose[2, 3] = 1.5  # camera 1.5 m above the floor z = 0
    depth = np.full((30, 40), 1.5, np.float32)
    depth[:, :3] = 0.0  # no reading
    geo = hha(depth, intr, pose)
    inner = (slice(5, 25), slice(8, 35))
    np.testing.assert_allclose(geo[0][inner], 1 / 1.5, rtol=1e-5)  # disparity
    np.testing.assert_allclose(geo[1][inner], 0.0, atol=1e-5)  # floor height
    np.testing.assert_allclose(geo[2][inner], 1.0, atol=1e-4)  # normal points up
    assert np.all(geo[:, :, :3] == 0)
    _, d = prepare_inputs(np.zeros((30, 40, 3), np.uint8), depth,
                          EncoderConfig(input_width=0, input_height=0), torch.device("cpu"),
                          intr, pose)
    assert d.shape == (1, 3, 30, 40)
    with pytest.raises(ValueError, match="intrinsics"):
        prepare_inputs(np.zeros((30, 40, 3), np.uint8), depth, EncoderConfig(),
                       torch.device("cpu"))


def pointconv_reference(conv: FusionAwarePointConv, rel, feats, valid) -> torch.Tensor:
    """One point and one neighbour at a time: sum W(dp) F(p + dp) / #valid, then FC."""
    rows = []
    for i in range(rel.shape[0]):
        acc = torch.zeros(conv.in_channels, conv.weight_out)
        for j in range(rel.shape[1]):
            if valid[i, j]:
                w = conv.weight_net(rel[i, j] / conv.coord_scale_m)  # (Cmid,)
                acc += torch.outer(feats[i, j], w)
        rows.append(acc.reshape(-1) / max(int(valid[i].sum()), 1))
    out = conv.fc(conv.norm(torch.stack(rows)))
    return out if conv.skip is None else out + conv.skip(feats[:, 0])


@pytest.mark.parametrize("n,k,skip", [(0, 9, False), (1, 1, True), (5, 9, False), (17, 4, True),
                                      (300, 9, True)])
def test_point_conv_matches_loop_reference(n, k, skip):
    torch.manual_seed(n)
    conv = FusionAwarePointConv(6, (8, 16, 16), 5, (12, 7), 0.1, center_skip=skip).eval()
    if skip:
        torch.nn.init.normal_(conv.skip.weight)  # zero at init; make it matter here
    rel, feats = torch.randn(n, k, 3) * 0.1, torch.randn(n, k, 6)
    valid = torch.rand(n, k) > 0.3
    if n:
        valid[:, 0] = True
    if n > 2:
        valid[2] = False  # no valid neighbour at all: a zero convolution, no 0/0
    with torch.no_grad():
        got = conv(rel, feats, valid)
        assert got.shape == (n, 7)
        if n:
            torch.testing.assert_close(got, pointconv_reference(conv, rel, feats, valid),
                                       atol=1e-5, rtol=1e-4)


def test_point_conv_ignores_invalid_neighbours():
    torch.manual_seed(0)
    conv = FusionAwarePointConv(4, (8,), 3, (5,), 0.1).eval()
    rel, feats = torch.randn(3, 6, 3), torch.randn(3, 6, 4)
    valid = torch.ones(3, 6, dtype=torch.bool)
    valid[:, 3:] = False
    other = feats.clone()
    other[:, 3:] = 1e3
    torch.testing.assert_close(conv(rel, feats, valid), conv(rel, other, valid))


def test_paper_config_sizes():
    c = ModelConfig.paper()
    assert c.encoder.kind == "fusenet" and c.encoder.out_channels == 128
    assert c.pointconv.weight_hidden == (8, 16, 16) and c.pointconv.weight_out == 32
    assert c.pointconv.fc == (1024, 256, 128) and c.pointconv.neighbours == 8


def test_uncertainty_kinds():
    logits = torch.tensor([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [2.0, 1.0, 0.0]])
    ent = uncertainty(logits, "entropy")
    assert ent[0] == pytest.approx(1.0) and ent[1] < 1e-3 and 0 < ent[2] < 1
    ratio = uncertainty(logits, "top2_ratio")
    logp = torch.log_softmax(logits[2], 0)
    assert ratio[0] == pytest.approx(1.0)
    assert ratio[2] == pytest.approx(float(logp[0] / logp[1]))
    assert ratio[1] < ratio[2] < ratio[0]
    with pytest.raises(ValueError, match="uncertainty"):
        uncertainty(logits, "margin")


def test_config_round_trip_and_errors():
    c = ModelConfig.preset("light", {"pointconv": {"neighbours": 4}, "uncertainty": "top2_ratio"})
    assert c.pointconv.neighbours == 4 and c.encoder.kind == "light"
    assert ModelConfig.from_dict(c.to_dict()) == c
    with pytest.raises(ValueError, match="bogus"):
        ModelConfig.preset("light", {"bogus": 1})
    with pytest.raises(ValueError, match=r"encoder\.kind"):
        EncoderConfig(kind="resnet").validate()
    with pytest.raises(ValueError, match="preset"):
        ModelConfig.preset("huge")
    with pytest.raises(ValueError, match="neighbours"):
        ModelConfig(pointconv=PointConvConfig(neighbours=0))


def test_f2f_uncertainty_rule_defaults_and_legacy_configs():
    assert ModelConfig.light().f2f_uncertainty == "conv"  # the paper's U(p, i)
    assert ModelConfig.paper().f2f_uncertainty == "conv"
    saved = ModelConfig.light().to_dict()
    assert ModelConfig.from_dict(saved).f2f_uncertainty == "conv"
    del saved["f2f_uncertainty"]  # a config saved before the setting existed
    assert ModelConfig.from_dict(saved).f2f_uncertainty == "fused"
    with pytest.raises(ValueError, match="f2f_uncertainty"):
        ModelConfig(f2f_uncertainty="mean")


def test_weights_round_trip(tmp_path):
    torch.manual_seed(0)
    model = FAPCNet(ModelConfig.preset("light", {"encoder": {"widths": (8, 8, 16, 16)}})).eval()
    save_weights(model, tmp_path / "w.pt", {"note": "test"})
    loaded = load_weights(tmp_path / "w.pt", "cpu")
    assert loaded.config == model.config and not loaded.training
    color = np.random.default_rng(0).integers(0, 255, (60, 80, 3), dtype=np.uint8)
    depth = np.full((60, 80), 1.5, np.float32)
    with torch.no_grad():
        intr, pose = Intrinsics(70.0, 70.0, 39.5, 29.5, 80, 60), np.eye(4)
        torch.testing.assert_close(model.encode_frame(color, depth, intr, pose),
                                   loaded.encode_frame(color, depth, intr, pose))


def test_weights_digest_tells_weights_apart_but_not_copies(tmp_path):
    config = ModelConfig.preset("light", {"encoder": {"widths": (8, 8, 16, 16)}})
    torch.manual_seed(0)
    model = FAPCNet(config).eval()
    save_weights(model, tmp_path / "w.pt")
    digest = weights_digest(model)
    assert weights_digest(load_weights(tmp_path / "w.pt", "cpu")) == digest
    torch.manual_seed(1)
    assert weights_digest(FAPCNet(config)) != digest  # same config and name, other values
    with torch.no_grad():
        next(model.parameters()).view(-1)[0] += 1e-6
    assert weights_digest(model) != digest
    assert weights_digest(load_weights(tmp_path / "w.pt", "cpu").half()) != digest


def test_a_save_killed_halfway_leaves_the_previous_weights(tmp_path, monkeypatch):
    """best.pt is rewritten whenever validation improves: a run killed while writing it
    must leave the previous best, loadable, and no half-written file beside it."""
    import io

    config = ModelConfig.preset("light", {"encoder": {"widths": (8, 8, 16, 16)}})
    torch.manual_seed(0)
    path = tmp_path / "best.pt"
    save_weights(FAPCNet(config), path, {"val_miou": 0.1})
    before = path.read_bytes()
    real_save = torch.save

    def killed_halfway(obj, f, *args, **kwargs):
        buf = io.BytesIO()
        real_save(obj, buf)
        half = buf.getvalue()[: len(buf.getvalue()) // 2]
        if hasattr(f, "write"):
            f.write(half)
        else:  # a path
            with open(f, "wb") as out:
                out.write(half)
        raise KeyboardInterrupt("killed while saving")

    monkeypatch.setattr(torch, "save", killed_halfway)
    with pytest.raises(KeyboardInterrupt):
        save_weights(FAPCNet(config), path, {"val_miou": 0.2})
    monkeypatch.undo()
    assert path.read_bytes() == before and sorted(tmp_path.iterdir()) == [path]
    assert load_weights(path, "cpu").config == config


def test_shipped_weights_load_when_present():
    from fapc.model import DEFAULT_WEIGHTS, load_default_model

    if not DEFAULT_WEIGHTS.exists():
        pytest.skip("no shipped weights in this checkout")
    model = load_default_model("cpu")
    assert model.config.encoder.kind == "light" and not model.training
    assert all(math.isfinite(float(p.detach().sum())) for p in model.parameters())
