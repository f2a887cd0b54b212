"""Camera geometry: back-projection and projection."""

from fapc.geometry.backproject import PixelPoints, Projection, backproject, project, valid_pixels

__all__ = ["PixelPoints", "Projection", "backproject", "project", "valid_pixels"]
