"""`FrameRenderer`: the viewer's 3-D renderer, the frame pipeline (`render.frame`) behind the
viewer's renderer protocol (`render.viewer.renderer`).

The camera orbits the pool centre (yaw about the vertical, pitch above the horizon); below the
water it stands inside the pool and turns with the same yaw. Camera, sun and scene are array
leaves of the jitted frame, so orbiting or moving the sun never recompiles; switching chromatic
aberration or the view compiles its variant once.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import jaxcaustics as jc
from jaxcaustics.scene import preset

from ..camera import clip_to_pixels, look_at, project, unproject_to_plane
from ..frame import Renderer
from .renderer import check_sun

TARGET = (0.0, -0.55, -0.25)
"""The point the camera above the water orbits and looks at."""


class FrameRenderer:
    """The pool in 3-D: caustics, shadows, reflection, refraction (see `render.frame`).

    - `size`: frame width = height in pixels.
    - `scene`: a preset name (`jaxcaustics.scene.PRESETS`, default `"pool"`).
    - `caustic_resolution`: light-map resolution (default: the water grid's N).
    """

    def __init__(self, size: int = 512, *, scene: str = "pool", caustic_resolution: int | None = None):
        self.size = (int(size), int(size))
        self.scene = preset(scene)
        self.caustic_resolution = caustic_resolution
        self.yaw, self.pitch, self.distance = 0.0, 0.95, 3.0
        self.below = False
        self.chromatic = True
        self.last_warning: str | None = None
        self._renderers: dict = {}

    @property
    def sun(self) -> np.ndarray:
        """The unit sun direction `(3,)` (the way light travels)."""
        return np.asarray(self.scene.light_dir)

    # -- camera ---------------------------------------------------------------------------
    def camera(self):
        """The current `render.Camera`."""
        w, h = self.size
        if self.below:
            eye = (0.85 * np.sin(self.yaw), -0.6, 0.85 * np.cos(self.yaw))
            target = (-0.6 * np.sin(self.yaw), -0.15, -0.6 * np.cos(self.yaw))
            return look_at(eye, target, fov_y_deg=75.0, width=w, height=h)
        c = np.cos(self.pitch)
        eye = np.asarray(TARGET) + self.distance * np.array(
            [np.sin(self.yaw) * c, np.sin(self.pitch), np.cos(self.yaw) * c])
        return look_at(eye, TARGET, fov_y_deg=45.0, width=w, height=h)

    def unproject(self, px: float, py: float):
        point, hit = unproject_to_plane(self.camera(), px, py, 0.0)
        if not bool(hit):
            return None
        x, z = float(point[0]), float(point[2])
        return (x, z) if abs(x) <= 1.0 and abs(z) <= 1.0 else None

    def project(self, x: float, y: float, z: float):
        cam = self.camera()
        clip = project(cam, jnp.array([x, y, z], cam.eye.dtype))
        if float(clip[3]) <= 0:
            return None
        p = clip_to_pixels(cam, clip)
        return float(p[0]), float(p[1])

    def orbit(self, dyaw: float, dpitch: float) -> None:
        self.yaw = float(self.yaw + dyaw)
        self.pitch = float(np.clip(self.pitch + dpitch, 0.25, 1.45))

    # -- settings -------------------------------------------------------------------------
    def set_view(self, below: bool) -> None:
        self.below = bool(below)

    def set_sun(self, direction) -> None:
        d = check_sun(direction)
        self.scene = eqx.tree_at(lambda s: s.light_dir, self.scene, jnp.asarray(d, self.scene.light_dir.dtype))
        self._renderers.clear()  # their flat-water light maps belong to the old sun

    def set_chromatic(self, on: bool) -> None:
        self.chromatic = bool(on)

    def _renderer(self, n: int) -> Renderer:
        key = (self.below, self.chromatic, n)
        if key not in self._renderers:
            self._renderers[key] = Renderer(self.scene, self.camera(), view="below" if self.below else "above",
                                            chromatic=self.chromatic,
                                            caustic_resolution=self.caustic_resolution or n)
        r = self._renderers[key]
        r.camera = self.camera()  # array leaves: no recompile
        return r

    def warm_up(self, n: int) -> None:
        """Compile the current settings' frames (flat and wavy water) for an `(n, n)` grid."""
        x, z = jc.mesh(n)
        for h in (jnp.zeros((n, n)), 1e-3 * jnp.cos(7 * x) * jnp.cos(5 * z)):
            self._renderer(n)(h).block_until_ready()

    def render(self, state):
        height = jnp.asarray(state.height, jnp.float32)
        timings: dict = {}
        try:
            rgb = self._renderer(height.shape[0])(height, timings)
            self.last_warning = None
        except ValueError as e:  # waves steeper than the sun's elevation: show calm water's light
            self.last_warning = str(e)
            rgb = self._renderer(height.shape[0])(jnp.zeros_like(height), timings)
        return np.asarray(rgb, np.float32), timings
