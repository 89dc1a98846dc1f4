"""Visualisation: bird's-eye-view renders and a dependency-free PNG writer."""
from .bev import CLASS_COLORS, class_palette, render_bev
from .png import encode_png, write_png

__all__ = ["CLASS_COLORS", "class_palette", "encode_png", "render_bev", "write_png"]
