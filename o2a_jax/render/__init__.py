"""CPU rendering: meshes, the `Renderer` protocol and the numpy z-buffer rasteriser.

Pixel convention (whole project): integer pixel coordinates are pixel centres; see
`o2a_jax.render.base`.
"""

from .base import Light, Renderer, RenderOutput
from .mesh import Mesh
from .rasterizer import NumpyRasterizer

__all__ = ["Light", "Mesh", "NumpyRasterizer", "RenderOutput", "Renderer"]
