"""Camera geometry: back-projection and projection; planes of a point map."""

from fapc.geometry.backproject import PixelPoints, Projection, backproject, project, valid_pixels
from fapc.geometry.planes import (
    Floor,
    Plane,
    floor_and_desk,
    horizontal_planes,
    point_normals,
    vertical_planes,
)

__all__ = ["Floor", "PixelPoints", "Plane", "Projection", "backproject", "floor_and_desk",
           "horizontal_planes", "point_normals", "project", "valid_pixels", "vertical_planes"]
