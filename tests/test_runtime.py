"""The encoder on ONNX Runtime and OpenVINO (fapc/model/runtime.py) against torch."""

from __future__ import annotations

import importlib.util
import logging
import os

import numpy as np
import pytest
import torch

from fapc.data.synthetic import SyntheticScan
from fapc.model import DEFAULT_WEIGHTS, FAPCNet, ModelConfig, load_weights
from fapc.model import runtime as rt
from fapc.model.runtime import TOLERANCE, runtime_order

RUNTIMES = ("onnxruntime", "openvino")


def need(package: str) -> None:
    """Skip without ``package``, except under CI, which installs it (fapc[runtimes])."""
    if importlib.util.find_spec(package) is None:
        if os.environ.get("CI") == "true":
            pytest.fail(f"{package} is not installed; CI installs '.[dev,runtimes]'")
        pytest.skip(f"{package} is not installed (pip install 'fapc[runtimes]')")


@pytest.fixture(scope="module")
def frames():
    return list(SyntheticScan(9001, 3, 320, 240))


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One export folder for the tests that do not test the cache itself."""
    return tmp_path_factory.mktemp("onnx")


@pytest.fixture(scope="module")
def torch_model():
    return load_weights(DEFAULT_WEIGHTS, "cpu", runtime="torch")


def encode_all(model: FAPCNet, frames) -> list[torch.Tensor]:
    with torch.inference_mode():
        return [model.encode_frame(f.color, f.depth, f.intrinsics, f.pose) for f in frames]


@pytest.mark.parametrize("name", RUNTIMES)
def test_each_runtime_gives_torchs_features(name, frames, torch_model, cache):
    need(name)
    model = load_weights(DEFAULT_WEIGHTS, "cpu", runtime="torch")
    assert model.use_runtime(name, cache=cache) == name and model.runtime == name
    for got, want in zip(encode_all(model, frames), encode_all(torch_model, frames),
                         strict=True):
        assert got.shape == want.shape and got.dtype == torch.float32
        assert float((got - want).abs().max()) <= TOLERANCE


def test_auto_is_onnxruntime_on_cpu_for_the_light_encoder(tmp_path, monkeypatch):
    need("onnxruntime")
    monkeypatch.setenv("FAPC_CACHE_DIR", str(tmp_path))
    assert load_weights(DEFAULT_WEIGHTS, "cpu", runtime="auto").runtime == "onnxruntime"
    assert load_weights(DEFAULT_WEIGHTS, "cpu").runtime == "torch"  # the library's default
    assert runtime_order("auto", "light", torch.device("cpu"))[0] == "onnxruntime"
    assert runtime_order("auto", "light", torch.device("cuda")) == ()  # torch on CUDA
    assert runtime_order("auto", "fusenet", torch.device("cpu")) == ()


def test_the_export_is_cached_by_the_weights(tmp_path, monkeypatch):
    need("onnxruntime")
    model = load_weights(DEFAULT_WEIGHTS, "cpu", runtime="torch")
    model.use_runtime("onnxruntime", cache=tmp_path)
    files = sorted(tmp_path.iterdir())
    assert len(files) == 1 and files[0].suffix == ".onnx"

    def no_export(*args):
        raise AssertionError("exported again")

    monkeypatch.setattr(rt, "_export", no_export)
    assert load_weights(DEFAULT_WEIGHTS, "cpu", runtime="torch").use_runtime(
        "onnxruntime", cache=tmp_path) == "onnxruntime"
    monkeypatch.undo()
    with torch.no_grad():
        model.encoder.head.bias.add_(1.0)  # other weights: another file, their features
    model.use_runtime("onnxruntime", cache=tmp_path)
    assert len(list(tmp_path.iterdir())) == 2


def test_an_unwritable_cache_uses_a_temporary_file(tmp_path, caplog):
    need("onnxruntime")
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    model = load_weights(DEFAULT_WEIGHTS, "cpu", runtime="torch")
    with caplog.at_level(logging.WARNING):
        assert model.use_runtime("onnxruntime", cache=blocked / "onnx") == "onnxruntime"
    assert "FAPC_CACHE_DIR" in caplog.text


def test_gradients_and_training_run_the_torch_module(cache, frames):
    need("onnxruntime")
    model = load_weights(DEFAULT_WEIGHTS, "cpu", runtime="torch")
    model.use_runtime("onnxruntime", cache=cache)
    f = frames[0]
    out = model.encode_frame(f.color, f.depth, f.intrinsics, f.pose)  # gradients enabled
    assert out.requires_grad


def test_what_no_runtime_can_run_falls_back_to_torch_saying_why(tmp_path, caplog):
    torch.manual_seed(0)
    paper = FAPCNet(ModelConfig.paper()).eval()  # input size follows the frame
    with caplog.at_level(logging.WARNING):
        assert paper.use_runtime("onnxruntime", cache=tmp_path) == "torch"
    assert "input_width 0" in caplog.text
    assert paper.use_runtime("auto", cache=tmp_path) == "torch"  # no warning: torch is its best
    with pytest.raises(ValueError, match="runtime must be one of"):
        paper.use_runtime("tensorrt")


def test_a_runtime_that_disagrees_with_torch_is_not_used(cache, monkeypatch, caplog):
    need("onnxruntime")
    real = rt.onnxruntime_run

    def off_by_one(path, threads):
        run = real(path, threads)
        return lambda rgb, depth: run(rgb, depth) + 1.0

    monkeypatch.setattr(rt, "onnxruntime_run", off_by_one)
    model = load_weights(DEFAULT_WEIGHTS, "cpu", runtime="torch")
    with caplog.at_level(logging.WARNING):
        assert model.use_runtime("onnxruntime", cache=cache) == "torch"
    assert "from torch's on the probe" in caplog.text


def test_a_missing_package_falls_back_to_torch(tmp_path, monkeypatch, caplog):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name in RUNTIMES else real(name, *a))
    model = load_weights(DEFAULT_WEIGHTS, "cpu", runtime="torch")
    with caplog.at_level(logging.WARNING):
        assert model.use_runtime("openvino", cache=tmp_path) == "torch"
    assert "openvino is not installed" in caplog.text
    assert model.use_runtime("auto", cache=tmp_path) == "torch"


def test_segmenter_labels_are_torchs_on_the_runtime(cache, frames, torch_model):
    need("onnxruntime")
    from fapc.pipeline import OnlineSegmenter, SegmenterConfig

    model = load_weights(DEFAULT_WEIGHTS, "cpu", runtime="torch")
    model.use_runtime("onnxruntime", cache=cache)
    config = SegmenterConfig(points_per_frame=2048, device="cpu")
    a, b = OnlineSegmenter(config, model=model), OnlineSegmenter(config, model=torch_model)
    for f in frames:
        oa, ob = a.step(f), b.step(f)
        np.testing.assert_array_equal(oa.point_ids, ob.point_ids)
        np.testing.assert_array_equal(oa.labels, ob.labels)
        np.testing.assert_allclose(oa.confidence, ob.confidence, atol=1e-3)


@pytest.mark.parametrize("runtime", ["torch", *RUNTIMES])
def test_the_server_loads_its_model_on_the_runtime_it_is_given(runtime, monkeypatch, cache):
    from fapc.server.app import load_model
    from fapc.server.config import ModelSettings

    if runtime != "torch":
        need(runtime)
    monkeypatch.setenv("FAPC_CACHE_DIR", str(cache))
    for weights in ("", "untrained"):
        model, _ = load_model(ModelSettings(weights=weights, device="cpu", runtime=runtime))
        assert model.runtime == runtime
