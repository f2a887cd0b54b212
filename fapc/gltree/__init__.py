"""Global-local trees: the dynamic point map of one scan (paper section 3.1).

    from fapc.gltree import GLTree, GLTreeConfig
    tree = GLTree(GLTreeConfig())
    res = tree.update(points, frame_index)      # points (P, 3) float32, world metres
    nb = tree.ring_neighbours(res.ids[res.ids >= 0], 16)
"""

from .config import GLTreeConfig
from .tree import GLTree, Neighbourhood, UpdateResult

__all__ = ["GLTree", "GLTreeConfig", "Neighbourhood", "UpdateResult"]
