"""Saving and loading weights together with the configuration that shapes them.

A weights file is a ``torch.save`` dict ``{"format": 1, "model_config": {...},
"state_dict": {...}, "temperature": T, ...}``; ``temperature`` (> 0; files without it:
1.0) divides the logits for the reported confidence only (``fapc calibrate`` fits it).
The shipped light weights live in ``fapc/weights/`` with a JSON
beside them recording how they were trained.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path
from typing import Any

import torch

from fapc.model.config import ModelConfig
from fapc.model.fapc_net import FAPCNet

log = logging.getLogger(__name__)

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "fapc_light.pt"
FORMAT = 1


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``None``/"auto" -> CUDA when available, else CPU; anything else as given."""
    if device is None or (isinstance(device, str) and device == "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but CUDA is not available")
    return device


def save_weights(model: FAPCNet, path: str | Path, extra: dict[str, Any] | None = None) -> None:
    """Write the model's config and parameters (on CPU) to ``path``.

    Atomically: the file is written beside it as ``<name>.tmp`` and renamed over ``path``,
    so a run killed while saving leaves the previous weights, never half of a file.
    """
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    blob = {"format": FORMAT, "model_config": model.config.to_dict(), "state_dict": state,
            "temperature": float(getattr(model, "temperature", 1.0))}
    blob.update(extra or {})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with tmp.open("wb") as f:
            torch.save(blob, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:  # interrupted too: no half-written .tmp left behind
        tmp.unlink(missing_ok=True)
        raise


def _read_weights(path: str | Path) -> dict[str, Any]:
    """The dict of a weights file; ValueError in one line for a file that is not one (a
    truncated file, another torch file, a training checkpoint)."""
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except Exception as err:  # torch raises many kinds for a damaged file
        said = [line for line in str(err).splitlines() if line.strip()] or [""]
        raise ValueError(f"{path} cannot be read as weights: truncated, or not a file "
                         f"torch.save wrote ({type(err).__name__}: "
                         f"{said[0].split('. ')[0]})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        if isinstance(blob, dict) and {"model", "optimizer", "step"} <= set(blob):
            raise ValueError(f"{path} is a training checkpoint (what fapc train --resume "
                             "reads), not a weights file: use the run's best.pt or final.pt")
        found = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise ValueError(f"{path}: unknown weights format {found!r}")
    return blob


def load_weights(path: str | Path, device: str | torch.device | None = None,
                 runtime: str = "torch") -> FAPCNet:
    """A model in eval mode from a file written by :func:`save_weights`; ValueError for
    a file that is not one. ``runtime``: where its encoder runs at inference
    (:meth:`FAPCNet.use_runtime`; "auto" = the measured best on the device). The library
    runs torch unless asked (evaluation and training figures stay torch's); the server
    and the demo take "auto" (``model.runtime``)."""
    blob = _read_weights(path)
    model = FAPCNet(ModelConfig.from_dict(blob["model_config"]))
    try:
        model.load_state_dict(blob["state_dict"])
    except RuntimeError as err:
        raise ValueError(f"{path}: its parameters do not fit its model config "
                         f"({str(err).splitlines()[0]})") from None
    model.temperature = _temperature(path, blob.get("temperature", 1.0))
    model = model.to(resolve_device(device)).eval()
    model.use_runtime(runtime)
    return model


def _temperature(path: str | Path, value: Any) -> float:
    """A weights file's recorded temperature, checked: a finite number > 0."""
    try:
        t = float(value)
    except (TypeError, ValueError):
        t = math.nan
    if not (math.isfinite(t) and t > 0):
        raise ValueError(f"{path}: temperature must be a finite number > 0, got {value!r}")
    return t


def weights_meta(path: str | Path) -> dict[str, Any]:
    """What a weights file records besides its config and parameters (``train_steps``,
    ``neighbourhood`` it was trained with, ``val_miou`` ...); {} for none. ValueError for
    a file that is not a weights file."""
    blob = _read_weights(path)
    return {k: v for k, v in blob.items() if k not in ("format", "model_config", "state_dict")}


def load_default_model(device: str | torch.device | None = None,
                       runtime: str = "torch") -> FAPCNet:
    """The shipped light weights (``fapc/weights/fapc_light.pt``), eval mode.

    Args:
        device: "cpu", "cuda", a ``torch.device``, or ``None``/"auto" (CUDA if present).
        runtime: where the encoder runs at inference, as :func:`load_weights`.
    """
    if not DEFAULT_WEIGHTS.exists():
        raise FileNotFoundError(f"shipped weights missing: {DEFAULT_WEIGHTS}")
    log.debug("loading %s", DEFAULT_WEIGHTS)
    return load_weights(DEFAULT_WEIGHTS, device, runtime)
