"""The viewer's renderer protocol, and `TopDownRenderer` (floor caustics seen from above).

A renderer turns the water state into a linear-RGB frame and maps pixels back to the water.
The server owns one renderer and calls it from one thread at a time (under its own lock), so
implementations need no locking of their own.

**Pixel coordinates** `(px, py)` are continuous: the origin is the top-left corner of the
frame, `px` grows to the right, `py` downwards, and pixel `(row i, column j)` has its centre at
`(j + 0.5, i + 0.5)`.

**The protocol** (`Renderer`), exactly:

- `size`: `(width, height)` of the frames in pixels.
- `render(state) -> (rgb, timings)`: `rgb` a float32 `(height, width, 3)` linear-RGB array
  (display white is 1.0; values above 1 are allowed and clipped by the tone map);
  `timings` a dict pass name → milliseconds for this frame.
- `unproject(px, py) -> (x, z) | None`: where the camera ray through pixel `(px, py)` meets the
  water plane `y = 0` inside the pool `|x|, |z| ≤ 1`; `None` when it misses the pool.
- `project(x, y, z) -> (px, py) | None`: the pixel a world point falls on (`None` behind the
  camera); `unproject(*project(x, 0, z)) == (x, z)` inside the pool.
- `orbit(dyaw, dpitch)`: turn the camera about the pool centre (radians; a renderer with a
  fixed camera ignores it).
- `set_view(below)`: look at the water from above (`False`) or from below its surface (`True`).
- `set_sun(direction)`: the sun's direction `(3,)`, the way light travels (pointing down);
  `ValueError` for a direction it cannot use, leaving the old one.
- `set_chromatic(on)`: refraction with three indices of refraction (r, g, b) or one.

Optional: `warm_up(n)`, compile the variants the settings can switch to (for an `(n, n)` water
grid) without changing any setting; the server calls it at start, before streaming.

A 3-D renderer that implements these methods replaces `TopDownRenderer` in `Viewer` unchanged.
"""

from __future__ import annotations

import time
from typing import Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np

import jaxcaustics as jc

#: Water's index of refraction, one value, and one per colour channel (r, g, b) for chromatic
#: aberration (dispersion exaggerated a little so that the colour fringes are visible).
IOR = 1.333
IOR_RGB = (1.329, 1.333, 1.341)

#: The lowest sun a renderer accepts: elevation above the horizon, degrees.
MIN_SUN_ELEVATION = 30.0


@runtime_checkable
class Renderer(Protocol):
    """What the viewer needs from a renderer (see the module docstring for the contract)."""

    size: tuple[int, int]

    def render(self, state: jc.WaterState) -> tuple[np.ndarray, dict[str, float]]: ...

    def unproject(self, px: float, py: float) -> tuple[float, float] | None: ...

    def project(self, x: float, y: float, z: float) -> tuple[float, float] | None: ...

    def orbit(self, dyaw: float, dpitch: float) -> None: ...

    def set_view(self, below: bool) -> None: ...

    def set_sun(self, direction) -> None: ...

    def set_chromatic(self, on: bool) -> None: ...


def check_sun(direction) -> np.ndarray:
    """A unit sun direction from `direction` `(3,)`; `ValueError` unless finite, pointing down
    and at least `MIN_SUN_ELEVATION` degrees above the horizon."""
    d = np.asarray(direction, dtype=np.float64)
    if d.shape != (3,) or not np.all(np.isfinite(d)):
        raise ValueError(f"sun direction must be 3 finite numbers, got {direction!r}")
    norm = float(np.linalg.norm(d))
    if norm == 0.0:
        raise ValueError("sun direction must not be the zero vector")
    d = d / norm
    elevation = float(np.degrees(np.arcsin(-d[1])))
    if elevation < MIN_SUN_ELEVATION:
        raise ValueError(
            f"the sun must stand at least {MIN_SUN_ELEVATION:g}° above the horizon "
            f"(direction y < {-np.sin(np.radians(MIN_SUN_ELEVATION)):.3f} once normalised), "
            f"got {elevation:.1f}°"
        )
    return d


@jax.jit
def _shade_above(caustics, x, z):
    """Floor seen from above: tiles × caustic light inside the pool, a stone deck outside."""
    r = caustics.shape[0]
    if caustics.ndim == 2:
        caustics = caustics[..., None]
    # Continuous map indices of each pixel (cell-centre convention), bilinear lookup per channel.
    u = (z + 1.0) * (r / 2.0) - 0.5
    v = (x + 1.0) * (r / 2.0) - 0.5
    light = jnp.stack(
        [jax.scipy.ndimage.map_coordinates(caustics[..., c], [u, v], order=1, mode="nearest")
         for c in range(caustics.shape[-1])],
        axis=-1,
    )
    tile = 0.125
    gx = jnp.abs((x / tile) - jnp.round(x / tile)) * tile
    gz = jnp.abs((z / tile) - jnp.round(z / tile)) * tile
    grout = jnp.minimum(gx, gz) < 0.006
    base = jnp.where(grout[..., None], jnp.array([0.22, 0.34, 0.38]), jnp.array([0.36, 0.76, 0.90]))
    water = jnp.array([0.70, 0.90, 1.0])  # a little blue absorption on the way down and up
    floor = 0.5 * base * water * light
    inside = (jnp.abs(x) <= 1.0) & (jnp.abs(z) <= 1.0)
    rim = (jnp.maximum(jnp.abs(x), jnp.abs(z)) <= 1.03) & ~inside
    deck = jnp.where(rim[..., None], jnp.array([0.75, 0.74, 0.70]), jnp.array([0.36, 0.33, 0.30]))
    return jnp.where(inside[..., None], floor, deck).astype(jnp.float32)


@jax.jit
def _shade_below(height, x, z):
    """The water surface seen from below: sky through the surface, total internal reflection
    (dark) where the surface tilts past the critical angle."""
    n = height.shape[0]
    gx, gz = jc.height_gradient(height)
    u = (z + 1.0) * (n / 2.0) - 0.5
    v = (x + 1.0) * (n / 2.0) - 0.5
    sx = jax.scipy.ndimage.map_coordinates(gx, [u, v], order=1, mode="nearest")
    sz = jax.scipy.ndimage.map_coordinates(gz, [u, v], order=1, mode="nearest")
    cos_t = 1.0 / jnp.sqrt(1.0 + sx * sx + sz * sz)  # angle between the view ray and the normal
    sin_out = IOR * jnp.sqrt(jnp.maximum(0.0, 1.0 - cos_t * cos_t))
    through = jnp.clip(1.0 - sin_out, 0.0, 1.0) ** 0.5  # fades to 0 at total internal reflection
    sky = jnp.array([0.30, 0.55, 0.80])
    deep = jnp.array([0.01, 0.04, 0.07])
    colour = deep + (sky - deep) * through[..., None]
    inside = (jnp.abs(x) <= 1.0) & (jnp.abs(z) <= 1.0)
    return jnp.where(inside[..., None], colour, jnp.array([0.05, 0.06, 0.07])).astype(jnp.float32)


class TopDownRenderer:
    """The pool seen straight down (orthographic): floor caustics on a tiled floor.

    - `size`: frame width = height in pixels.
    - `resolution`: floor caustic map resolution (default: twice the water grid's, at most 512).
    - `extent`: half-width of the square the frame shows, world units (> 1: a deck around
      the pool, where clicks miss the water).
    - `depth`: pool depth (the floor is `y = -depth`).

    The camera is fixed: `orbit` does nothing. `set_view(True)` looks up at the surface from the
    floor (the image is mirrored left-right, as seen from below).
    """

    name = "topdown"

    def __init__(self, size: int = 512, *, resolution: int | None = None, extent: float = 1.1,
                 depth: float = 1.0):
        if isinstance(size, bool) or int(size) != size or size < 8:
            raise ValueError(f"size must be an integer >= 8, got {size!r}")
        if not (np.isfinite(extent) and extent >= 1.0):
            raise ValueError(f"extent must be >= 1 (the pool's half-width), got {extent!r}")
        self.size = (int(size), int(size))
        self.resolution = resolution
        self.extent = float(extent)
        self.depth = float(depth)
        self.below = False
        self.chromatic = False
        self.sun = np.array([0.0, -1.0, 0.0])
        self.last_warning: str | None = None

    # -- geometry --------------------------------------------------------------------------
    def _pixel_world(self, px, py):
        w, h = self.size
        e = self.extent
        x = -e + np.asarray(px, np.float64) * (2 * e / w)
        if self.below:
            x = -x
        z = -e + np.asarray(py, np.float64) * (2 * e / h)
        return x, z

    def unproject(self, px: float, py: float) -> tuple[float, float] | None:
        """Pixel → `(x, z)` on the water plane, `None` outside the pool (exact, orthographic)."""
        x, z = self._pixel_world(px, py)
        x, z = float(x), float(z)
        if abs(x) > 1.0 or abs(z) > 1.0:
            return None
        return x, z

    def project(self, x: float, y: float, z: float) -> tuple[float, float] | None:
        """World point → pixel (orthographic along y, so `y` does not move the pixel)."""
        w, h = self.size
        e = self.extent
        if self.below:
            x = -x
        return (float(x) + e) * w / (2 * e), (float(z) + e) * h / (2 * e)

    def _grid(self):
        w, h = self.size
        x, z = self._pixel_world(np.arange(w) + 0.5, np.arange(h) + 0.5)
        xx, zz = np.meshgrid(x, z)
        return jnp.asarray(xx, jnp.float32), jnp.asarray(zz, jnp.float32)

    # -- settings ----------------------------------------------------------------------------
    def orbit(self, dyaw: float, dpitch: float) -> None:
        """Fixed camera: ignored."""

    def set_view(self, below: bool) -> None:
        self.below = bool(below)

    def set_sun(self, direction) -> None:
        self.sun = check_sun(direction)

    def set_chromatic(self, on: bool) -> None:
        self.chromatic = bool(on)

    # -- frames ------------------------------------------------------------------------------
    def warm_up(self, n: int) -> None:
        """Compile every variant (one or three IORs, above and below) for `(n, n)` water,
        so that toggling a setting does not stall the stream; settings are unchanged."""
        x, z = self._grid()
        height = jnp.zeros((n, n), jnp.float32)
        resolution = self.resolution or min(2 * n, 512)
        for ior in (IOR, IOR_RGB):
            caustics = jc.floor_caustics(height, depth=self.depth, ior=ior, resolution=resolution)
            jax.block_until_ready(_shade_above(caustics, x, z))
        jax.block_until_ready(_shade_below(height, x, z))

    def render(self, state: jc.WaterState) -> tuple[np.ndarray, dict[str, float]]:
        """One frame of `state`: `(rgb (H, W, 3) float32 linear, {pass: ms})`."""
        x, z = self._grid()
        height = jnp.asarray(state.height, jnp.float32)
        timings = {}
        t0 = time.perf_counter()
        if self.below:
            rgb = np.asarray(_shade_below(height, x, z))
            timings["surface"] = 1e3 * (time.perf_counter() - t0)
            return rgb, timings
        ior = IOR_RGB if self.chromatic else IOR
        resolution = self.resolution or min(2 * height.shape[0], 512)
        try:
            caustics = jc.floor_caustics(height, depth=self.depth, ior=ior, light_dir=self.sun,
                                         resolution=resolution)
            self.last_warning = None
        except ValueError as e:  # e.g. a wave steeper than the sun's elevation: sun from above
            self.last_warning = str(e)
            caustics = jc.floor_caustics(height, depth=self.depth, ior=ior, resolution=resolution)
        caustics = jax.block_until_ready(caustics)
        t1 = time.perf_counter()
        timings["caustics"] = 1e3 * (t1 - t0)
        rgb = np.asarray(_shade_above(caustics, x, z))
        timings["shade"] = 1e3 * (time.perf_counter() - t1)
        return rgb, timings


#: The renderers `--renderer` can name: name → factory `(size) -> Renderer`. The 3-D frame
#: renderer registers here as `"frame"`; `"auto"` then picks it.
def _frame_renderer(size: int, *, scene: str = "pool") -> Renderer:
    """The 3-D frame pipeline (`render.viewer.frame_renderer`, imported when chosen)."""
    from .frame_renderer import FrameRenderer

    return FrameRenderer(size, scene=scene)


RENDERERS = {"topdown": TopDownRenderer, "frame": _frame_renderer}


def make_renderer(choice: str = "auto", size: int = 512, *, scene: str = "pool") -> Renderer:
    """The renderer named `choice` (a key of `RENDERERS`, or `"auto"`: `"frame"` where it is
    registered, else `"topdown"`) for `size`-pixel frames; the 3-D one shows the preset `scene`
    (the top-down view always shows the bare pool's floor)."""
    if choice == "auto":
        choice = "frame" if "frame" in RENDERERS else "topdown"
    if choice not in RENDERERS:
        raise ValueError(f"renderer must be 'auto' or one of {sorted(RENDERERS)}, got {choice!r}")
    return RENDERERS[choice](size, scene=scene) if choice == "frame" else RENDERERS[choice](size)
