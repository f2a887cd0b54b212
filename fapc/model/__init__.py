"""The networks: 2D encoders, the fusion-aware point convolution, the classifier."""

from fapc.model.config import EncoderConfig, ModelConfig, PointConvConfig
from fapc.model.encoder2d import (
    FuseNetEncoder,
    LightEncoder,
    build_encoder,
    init_weights,
    prepare_inputs,
)
from fapc.model.fapc_net import FAPCNet, uncertainty, weights_digest
from fapc.model.pixels import sample_pixel_features, sample_pixel_features_by_depth
from fapc.model.pointconv import FusionAwarePointConv
from fapc.model.weights import (
    DEFAULT_WEIGHTS,
    load_default_model,
    load_weights,
    resolve_device,
    save_weights,
    weights_meta,
)

__all__ = [
    "DEFAULT_WEIGHTS",
    "EncoderConfig",
    "FAPCNet",
    "FuseNetEncoder",
    "FusionAwarePointConv",
    "LightEncoder",
    "ModelConfig",
    "PointConvConfig",
    "build_encoder",
    "init_weights",
    "load_default_model",
    "load_weights",
    "prepare_inputs",
    "resolve_device",
    "sample_pixel_features",
    "sample_pixel_features_by_depth",
    "save_weights",
    "uncertainty",
    "weights_digest",
    "weights_meta",
]
