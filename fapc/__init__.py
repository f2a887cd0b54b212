"""FAPC: Fusion-Aware Point Convolution for online semantic 3D scene segmentation.

The method (CVPR 2020, Zhang et al.) as a library: dataset readers and a synthetic
scan generator (:mod:`fapc.data`), the global-local trees (:mod:`fapc.gltree`), the
networks (:mod:`fapc.model`) and one scan's online state (:mod:`fapc.pipeline`).
The gRPC service lives in :mod:`fapc.server` and its client in :mod:`fapc.client`;
this package never imports either.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
