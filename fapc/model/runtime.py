"""Where the 2D encoder runs at inference: torch, ONNX Runtime or OpenVINO (CPU).

The light encoder is a plain convolutional network of fixed input size; exported to ONNX
(torch's TorchScript exporter, about 2 s) it runs 1.5-1.7x faster on a CPU core under
ONNX Runtime or OpenVINO than under torch eager, within 3e-5 of torch's features
(``benchmarks/bench_encoder.py``; figures in docs/model.md). The export is cached on disk
(``cache_dir()``), named by the digest of the encoder's weights and the input size, so a
process starts from the cache in well under a second.

``runtime`` settings (``load_weights(..., runtime=...)``, the server's ``model.runtime``):
    "auto"         the measured best for the model on its device: for the light encoder
                   on CPU ONNX Runtime, else OpenVINO, else torch; torch on CUDA and
                   for FuseNet
    "torch"        always torch
    "onnxruntime", "openvino"
                   that runtime where it can run the encoder (CPU, fixed input size,
                   package installed, export possible, features within ``TOLERANCE``
                   of torch's on a probe input), else torch with a warning that says why

Only inference uses it (``FAPCNet.encode_frame`` without gradients); training, CUDA and
every fallback run the torch module itself.
"""

from __future__ import annotations

import importlib.util
import io
import logging
import os
import queue
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import nn

log = logging.getLogger(__name__)

RUNTIMES = ("auto", "torch", "onnxruntime", "openvino")
TOLERANCE = 1e-3  # max abs difference from torch's features on the probe input
OPSET = 17
BATCHED = ("rgb", "depth", "features")  # the inputs and output whose first axis is the batch
# (1, 3, h, w) float32 normalised RGB, (1, D, h, w) float32 depth -> (1, C2d, h', w')
EncoderRun = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class RuntimeUnavailable(RuntimeError):
    """A runtime that cannot run this encoder here; the message says why."""


def cache_dir() -> Path:
    """Folder of the exported encoders: ``$FAPC_CACHE_DIR``, else ``$XDG_CACHE_HOME/fapc``,
    else ``~/.cache/fapc``; ``onnx/`` inside it."""
    root = os.environ.get("FAPC_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"),
        "fapc")
    return Path(root) / "onnx"


def runtime_order(name: str, encoder_kind: str, device: torch.device) -> tuple[str, ...]:
    """The runtimes to try, in order, for setting ``name``; () = torch.

    "auto" on CPU for the light encoder: ONNX Runtime, then OpenVINO (the order they
    measured in); torch on CUDA and for FuseNet (whose max-unpooling the exporter cannot
    write, and which ONNX Runtime ran only 9 % faster, 7e-3 from torch).
    """
    if name not in RUNTIMES:
        raise ValueError(f"runtime must be one of {RUNTIMES}, got {name!r}")
    if name == "torch" or (name == "auto" and (device.type != "cpu"
                                               or encoder_kind != "light")):
        return ()
    return ("onnxruntime", "openvino") if name == "auto" else (name,)


def build_encoder_run(
    encoder: nn.Module, name: str, inputs: tuple[torch.Tensor, torch.Tensor], digest: str,
    threads: int, cache: Path | None = None,
) -> EncoderRun:
    """The encoder on runtime ``name`` ("onnxruntime" or "openvino"), checked against torch.

    Args:
        encoder: the torch module, eval mode, on the CPU.
        inputs: a probe (1, 3, h, w) RGB and (1, D, h, w) depth of the encoder's input size.
        digest: names the weights (``weights_digest``); the cache file is keyed by it.
        threads: intra-op threads of the runtime (torch's, as the caller runs).
        cache: the folder of exported files (``cache_dir()`` when None).
    Raises:
        RuntimeUnavailable: package missing, export failed, or features further than
            ``TOLERANCE`` from torch's on the probe.
    """
    if importlib.util.find_spec(name) is None:
        raise RuntimeUnavailable(f"package {name} is not installed (pip install "
                                 "'fapc[runtimes]')")
    path = _exported(encoder, inputs, digest, cache or cache_dir())
    run = (onnxruntime_run if name == "onnxruntime" else openvino_run)(path, threads)
    with torch.inference_mode():
        want = encoder(*inputs)
    got = run(*inputs)
    diff = float((got - want).abs().max()) if got.shape == want.shape else float("inf")
    if not diff <= TOLERANCE:
        raise RuntimeUnavailable(f"{name} gave features {diff:.2e} from torch's on the probe "
                                 f"(tolerance {TOLERANCE:g})")
    log.debug("encoder on %s, %.1e from torch on the probe", name, diff)
    return run


def _exported(encoder: nn.Module, inputs: tuple[torch.Tensor, ...], digest: str,
              folder: Path) -> Path:
    """The ONNX file of ``encoder`` at the probe's input size: from the cache, else exported
    (atomically) into it; a cache folder that cannot be written gives a temporary one."""
    rgb, depth = inputs
    name = (f"encoder-{digest[:24]}-Nx{rgb.shape[3]}x{rgb.shape[2]}x{depth.shape[1]}"
            f"-torch{torch.__version__.split('+')[0]}.onnx")
    path = folder / name
    if path.exists():
        return path
    blob = _export(encoder, inputs)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{name}.{os.getpid()}.tmp")
        tmp.write_bytes(blob)
        os.replace(tmp, path)
    except OSError as err:
        log.warning("cannot write the encoder's ONNX export to %s (%s); using a temporary "
                    "file (set FAPC_CACHE_DIR to a writable folder)", folder, err)
        try:
            path = Path(tempfile.mkdtemp(prefix="fapc-onnx-")) / name
            path.write_bytes(blob)
        except OSError as again:
            raise RuntimeUnavailable(f"no folder to write the ONNX export to ({again})") \
                from None
    return path


def _export(encoder: nn.Module, inputs: tuple[torch.Tensor, ...]) -> bytes:
    """ONNX bytes of ``encoder`` at the probe's image size, any batch size (TorchScript
    exporter)."""
    try:
        import onnx  # noqa: F401  (the exporter needs it)
    except ImportError:
        raise RuntimeUnavailable("package onnx is not installed (pip install "
                                 "'fapc[runtimes]')") from None
    buf = io.BytesIO()
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the exporter's deprecation and tracer notes
            torch.onnx.export(encoder, inputs, buf, input_names=["rgb", "depth"],
                              output_names=["features"], opset_version=OPSET, dynamo=False,
                              dynamic_axes={n: {0: "batch"} for n in BATCHED})
    except Exception as err:  # an operator ONNX lacks (FuseNet's max_unpool2d), ...
        raise RuntimeUnavailable(f"the encoder cannot be exported to ONNX "
                                 f"({type(err).__name__}: {str(err).splitlines()[0]})") from None
    return buf.getvalue()


def onnxruntime_run(path: Path, threads: int) -> EncoderRun:
    """The ONNX file ``path`` under ONNX Runtime on the CPU, ``threads`` intra-op threads."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # idle intra-op threads sleep instead of spinning: the server's workers share the cores
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])

    def run(rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        feed = {"rgb": _array(rgb), "depth": _array(depth)}
        return torch.from_numpy(session.run(None, feed)[0])  # thread-safe

    return run


def openvino_run(path: Path, threads: int) -> EncoderRun:
    """The ONNX file ``path`` under OpenVINO on the CPU, float32, ``threads`` threads."""
    import openvino as ov

    compiled = ov.Core().compile_model(str(path), "CPU", {
        "INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
        "INFERENCE_PRECISION_HINT": "f32",  # not bf16 where the CPU has it: torch's answer
        "ENABLE_CPU_PINNING": False,  # the server's workers share the cores
    })
    requests: queue.SimpleQueue = queue.SimpleQueue()  # one request per concurrent caller

    def run(rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        try:
            request = requests.get_nowait()
        except queue.Empty:
            request = compiled.create_infer_request()
        try:
            request.infer({"rgb": _array(rgb), "depth": _array(depth)})
            return torch.from_numpy(request.get_output_tensor(0).data.copy())
        finally:
            requests.put(request)

    return run


def _array(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().numpy(), np.float32)
