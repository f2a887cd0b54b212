"""Starting a wider light encoder from trained narrower weights, keeping what they compute.

A light encoder's stages append channels at the end when they widen (``widths``, and the
depth branch's ``max(8, width // 2)``). :func:`widen_state` gives the wider model the
trained weights in the first channels of every tensor, keeps the fresh initialisation of
the new output channels (random convolutions, BatchNorm at identity) and zeroes every
weight that reads a new channel. Nothing downstream sees the new channels at first, so
the wider model computes what the narrow one did (in eval mode, to float rounding), and
training grows them from there (the weights out of them get gradients, being zero while
their inputs are not). The first stage's width also sizes the decoder, so it must stay.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from fapc.model.config import ModelConfig

ENCODER_PREFIX = "encoder."


def widens(old: ModelConfig, new: ModelConfig) -> bool:
    """Whether ``new`` is ``old`` with a wider light encoder and nothing else changed;
    ``ValueError`` when the widths differ in a way :func:`widen_state` cannot start from."""
    if old == new or old.encoder.kind != "light" or new.encoder.kind != "light":
        return False
    if replace(new, encoder=replace(new.encoder, widths=old.encoder.widths)) != old:
        return False  # other settings differ too: not a widening
    was, wide = tuple(old.encoder.widths), tuple(new.encoder.widths)
    if wide[0] != was[0] or any(w < v for w, v in zip(wide, was, strict=True)):
        raise ValueError(f"encoder.widths {list(wide)} cannot start from {list(was)}: the "
                         "first stage must stay and no stage may narrow")
    return True


def widen_state(old: dict[str, torch.Tensor], fresh: dict[str, torch.Tensor]
                ) -> dict[str, torch.Tensor]:
    """The wider model's state: ``fresh`` (its own initialisation) with ``old`` in the
    leading channels of each encoder tensor and zero weights on the new input channels."""
    state = {}
    for key, init in fresh.items():
        trained = old.get(key)
        if trained is None:
            raise ValueError(f"widening: the trained weights lack {key}")
        if trained.shape == init.shape:
            state[key] = trained.clone()
            continue
        grown = (key.startswith(ENCODER_PREFIX) and trained.dim() == init.dim()
                 and all(o <= n for o, n in zip(trained.shape, init.shape, strict=True)))
        if not grown:
            raise ValueError(f"widening: {key} {tuple(trained.shape)} -> {tuple(init.shape)}")
        value = init.clone()
        if value.dim() >= 2:  # (out, in, ...): old outputs must not read new inputs
            value[: trained.shape[0], trained.shape[1]:] = 0
        value[tuple(slice(0, s) for s in trained.shape)] = trained
        state[key] = value
    return state


__all__ = ["widen_state", "widens"]
