"""Named scenes for the command line and the viewer (`--scene NAME`)."""

from __future__ import annotations

from .primitives import sand_ripples
from .scene import Scene, default_scene

PRESETS = {
    "pool": (default_scene, "the paper's Fig. 1: tiled pool, floating ball, sun from an angle"),
    "bare": (lambda: Scene(), "the tiled pool alone, sun from an angle"),
    "ripples": (lambda: Scene(floor_relief=sand_ripples(), sphere_centers=[(-0.3, -0.55, 0.25)],
                              sphere_radii=[0.2]),
                "a rippled sand floor and a submerged ball"),
}
"""name → (constructor, one-line description)."""


def preset(name: str) -> Scene:
    """The scene called `name` (see `PRESETS`); `ValueError` naming the choices otherwise."""
    if not isinstance(name, str) or name not in PRESETS:
        raise ValueError(f"unknown scene {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name][0]()
