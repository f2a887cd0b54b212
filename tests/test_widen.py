"""Widening a trained light encoder: the wider model starts computing what the narrow one
did, then trains its new channels; impossible widenings are refused."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from fapc.model import FAPCNet, ModelConfig, save_weights
from fapc.model.widen import widen_state, widens

WIDE = (24, 64, 128, 160)


def wider(config: ModelConfig, widths=WIDE) -> ModelConfig:
    return replace(config, encoder=replace(config.encoder, widths=widths))


def trained_like(seed: int = 0) -> FAPCNet:
    """A light model with non-trivial BatchNorm statistics and affine parameters (a fresh
    one has BN at identity, which would hide a wrongly copied channel)."""
    torch.manual_seed(seed)
    model = FAPCNet(ModelConfig.light())
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    return model.eval()


def test_the_wider_encoder_starts_with_the_narrow_ones_output():
    narrow = trained_like()
    wide = FAPCNet(wider(narrow.config))
    wide.load_state_dict(widen_state(narrow.state_dict(), wide.state_dict()))
    wide.eval()
    torch.manual_seed(1)
    rgb, depth = torch.randn(2, 3, 120, 160), torch.randn(2, 3, 120, 160)
    with torch.no_grad():
        expected = narrow.encoder(rgb, depth)
        got = wide.encoder(rgb, depth)
    assert got.shape == expected.shape
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-4)
    fresh = FAPCNet(wider(narrow.config)).eval()  # without the widening: something else
    with torch.no_grad():
        assert not torch.allclose(fresh.encoder(rgb, depth), expected, atol=1e-2)
    for key, value in narrow.state_dict().items():  # every trained value is kept
        kept = wide.state_dict()[key][tuple(slice(0, s) for s in value.shape)]
        assert torch.equal(kept, value), key


def test_the_new_channels_train():
    """Weights reading a new channel start at zero but get gradients."""
    narrow = trained_like()
    wide = FAPCNet(wider(narrow.config))
    wide.load_state_dict(widen_state(narrow.state_dict(), wide.state_dict()))
    wide.train()
    conv = wide.encoder.rgb_stages[2][0][0].weight  # reads stage 1: 48 old + 16 new inputs
    assert conv.shape[1] == 64 and torch.count_nonzero(conv[:96, 48:]) == 0
    out = wide.encoder(torch.randn(2, 3, 120, 160), torch.randn(2, 3, 120, 160))
    out.square().mean().backward()
    assert torch.count_nonzero(conv.grad[:96, 48:]) > 0


def test_only_a_wider_light_encoder_is_a_widening():
    light = ModelConfig.light()
    assert widens(light, wider(light))
    assert not widens(light, light)
    other = replace(wider(light), pointconv=replace(light.pointconv, neighbours=16))
    assert not widens(light, other)  # something else changed as well: not a widening
    with pytest.raises(ValueError, match="first stage must stay"):
        widens(light, wider(light, (32, 64, 128, 160)))
    with pytest.raises(ValueError, match="no stage may narrow"):
        widens(light, wider(light, (24, 40, 128, 160)))
    pc = light.pointconv  # a point-convolution tensor that changed shape is no widening
    reshaped = replace(wider(light), pointconv=replace(pc, weight_out=2 * pc.weight_out))
    with pytest.raises(ValueError, match="widening: point_conv"):
        widen_state(FAPCNet(light).state_dict(), FAPCNet(reshaped).state_dict())


def test_fapc_train_starts_a_wider_encoder_from_narrow_weights(tmp_path, caplog):
    """init_from a narrower weights file with model.encoder.widths set: the run widens it
    instead of refusing the shapes, and its first state holds every trained value."""
    from fapc.data.synthetic import write_dataset
    from fapc.train import config_from_dict
    from fapc.train.trainer import Trainer

    write_dataset(tmp_path / "train", scenes=1, frames=2, width=64, height=48, seed=11)
    narrow = trained_like()
    path = tmp_path / "narrow.pt"
    save_weights(narrow, path)
    config = config_from_dict({
        "preset": "light", "model": {"encoder": {"widths": list(WIDE)}},
        "data": {"train": str(tmp_path / "train")}, "out": str(tmp_path / "run"),
        "init_from": str(path), "device": "cpu"})
    with caplog.at_level("INFO", logger="fapc.train.trainer"):
        trainer = Trainer(config, progress=False)
    assert "widening the encoder [24, 48, 96, 128] -> [24, 64, 128, 160]" in caplog.text
    assert tuple(trainer.model.config.encoder.widths) == WIDE
    for key, value in narrow.state_dict().items():
        kept = trainer.model.state_dict()[key][tuple(slice(0, s) for s in value.shape)]
        assert torch.equal(kept.cpu(), value), key
