"""The encoder batched across concurrent callers (fapc/model/batching.py)."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
from test_runtime import need

from fapc.data.synthetic import SyntheticScan
from fapc.model import DEFAULT_WEIGHTS, load_weights
from fapc.model.batching import EncoderBatcher
from fapc.pipeline import OnlineSegmenter, SegmenterConfig


def scaled(rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """A stand-in encoder whose rows depend on their own input only."""
    return rgb * 2 + depth.sum(dim=1, keepdim=True)


def call_together(batcher: EncoderBatcher, inputs: list[tuple[torch.Tensor, ...]]) -> list:
    """Each input from its own thread, released at once; the answers in input order."""
    answers: list = [None] * len(inputs)
    start = threading.Barrier(len(inputs))

    def call(i: int) -> None:
        start.wait()
        try:
            answers[i] = batcher(*inputs[i])
        except Exception as err:  # the test inspects it
            answers[i] = err

    threads = [threading.Thread(target=call, args=(i,)) for i in range(len(inputs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    return answers


def image(seed: int, h: int = 6, w: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(1, 3, h, w, generator=g), torch.rand(1, 2, h, w, generator=g)


def test_callers_at_once_share_one_forward_and_each_gets_its_row():
    batcher = EncoderBatcher(scaled, max_batch=3, wait_s=30.0)  # full long before the wait
    inputs = [image(i) for i in range(3)]
    answers = call_together(batcher, inputs)
    assert (batcher.forwards, batcher.inputs) == (1, 3)
    for got, x in zip(answers, inputs, strict=True):
        torch.testing.assert_close(got, scaled(*x), rtol=0, atol=0)


def test_a_lone_caller_runs_alone_after_the_wait():
    batcher = EncoderBatcher(scaled, max_batch=4, wait_s=0.01)
    x = image(7)
    torch.testing.assert_close(batcher(*x), scaled(*x), rtol=0, atol=0)
    assert (batcher.forwards, batcher.inputs) == (1, 1)


def test_images_of_different_sizes_never_share_a_forward():
    batcher = EncoderBatcher(scaled, max_batch=2, wait_s=0.2)
    inputs = [image(1), image(2, h=4)]
    answers = call_together(batcher, inputs)
    assert (batcher.forwards, batcher.inputs) == (2, 2)
    for got, x in zip(answers, inputs, strict=True):
        torch.testing.assert_close(got, scaled(*x), rtol=0, atol=0)


def test_an_error_reaches_every_caller_of_its_batch():
    def broken(rgb, depth):
        raise RuntimeError("out of memory")

    answers = call_together(EncoderBatcher(broken, max_batch=2, wait_s=30.0),
                            [image(1), image(2)])
    assert all(isinstance(a, RuntimeError) and "out of memory" in str(a) for a in answers)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="max_batch"):
        EncoderBatcher(scaled, max_batch=0, wait_s=0.0)
    with pytest.raises(ValueError, match="wait_s"):
        EncoderBatcher(scaled, max_batch=2, wait_s=float("nan"))


@pytest.mark.parametrize("runtime", ["torch", "onnxruntime"])
def test_two_sessions_batched_label_as_each_alone(runtime, tmp_path):
    """Two segmenters stepped on two threads with the encoder batched give the labels of
    the same segmenters stepped one after the other, unbatched."""
    if runtime != "torch":
        need(runtime)
    scans = [list(SyntheticScan(seed, 4, 160, 120)) for seed in (9001, 9002)]
    config = SegmenterConfig(points_per_frame=1024, device="cpu")

    def run(model) -> list[list]:
        segs = [OnlineSegmenter(config, model=model) for _ in scans]
        outs: list[list] = [[], []]

        def stream(i: int) -> None:
            for frame in scans[i]:
                outs[i].append(segs[i].step(frame))

        threads = [threading.Thread(target=stream, args=(i,)) for i in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=300)
        return outs

    model = load_weights(DEFAULT_WEIGHTS, "cpu", runtime="torch")
    model.use_runtime(runtime, cache=tmp_path)
    alone = run(model)
    model.use_batching(max_batch=2, wait_ms=30_000)  # a pair always forms
    together = run(model)
    assert (model.batcher.forwards, model.batcher.inputs) == (4, 8)
    for a_scan, b_scan in zip(alone, together, strict=True):
        for a, b in zip(a_scan, b_scan, strict=True):
            np.testing.assert_array_equal(a.point_ids, b.point_ids)
            np.testing.assert_array_equal(a.labels, b.labels)
            np.testing.assert_allclose(a.confidence, b.confidence, atol=1e-3)
    model.use_batching(max_batch=1, wait_ms=0)
    assert model.batcher is None
