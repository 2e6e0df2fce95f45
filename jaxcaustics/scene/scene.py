"""`Scene`: the pool, its floor, spheres, triangle meshes, their materials and the sun.

A scene is an `equinox.Module` pytree: geometry, materials, the floor texture and the sun
direction are array leaves (differentiable, changing them never recompiles); what decides
shapes and code paths (whether there is a pool, a floor relief, how many meshes) is static.

Receivers (the things light lands on, indexed in that order; `Scene.receiver_names()`):
with the pool, `0` floor, `1` wall `x = −1`, `2` wall `x = +1`, `3` wall `z = −1`, `4` wall
`z = +1`; then one per sphere, then one per mesh. Materials follow the same order.
"""

from __future__ import annotations

import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import concrete
from ..optics import check_depth, check_light_dir
from .primitives import Material, check_triangles, tile_texture

DEFAULT_SUN = (0.3, -1.0, 0.2)
"""The default scene's sun direction (normalised in `default_scene`)."""

POOL_RECEIVERS = ("floor", "wall -x", "wall +x", "wall -z", "wall +z")

# Default materials as `Material` arguments (built at call time: no arrays at import).
_TILE = ((0.85, 0.9, 0.95), 0.1, 20.0)
_WALL = ((0.7, 0.85, 0.95), 0.1, 20.0)
_BALL = ((0.9, 0.2, 0.15), 0.5, 60.0)
_MESH = ((0.6, 0.6, 0.6), 0.2, 30.0)


class Scene(eqx.Module):
    """An underwater scene lit by a directional sun (see the module docstring).

    Fields (array leaves): `depth` `()`; `floor_relief` `(M, M)` or `None`; `sphere_centers`
    `(S, 3)`; `sphere_radii` `(S,)`; `triangles` `(T, 3, 3)` (all meshes, concatenated);
    `triangle_mesh` `(T,)` int32 (which mesh each triangle belongs to); `albedo` `(K, 3)`,
    `specular` `(K,)`, `shininess` `(K,)` per receiver; `floor_texture` `(H, W, 3)` linear RGB
    over the floor square (row along z); `light_dir` `(3,)` unit sun direction.
    Static: `pool` (floor and walls present), `n_meshes`.
    """

    depth: jax.Array
    floor_relief: jax.Array | None
    sphere_centers: jax.Array
    sphere_radii: jax.Array
    triangles: jax.Array
    triangle_mesh: jax.Array
    albedo: jax.Array
    specular: jax.Array
    shininess: jax.Array
    floor_texture: jax.Array
    light_dir: jax.Array
    pool: bool = eqx.field(static=True)
    n_meshes: int = eqx.field(static=True)

    def __init__(self, *, depth=1.0, pool: bool = True, floor_relief=None, sphere_centers=(),
                 sphere_radii=(), meshes=(), materials=None, floor_texture=None,
                 light_dir=DEFAULT_SUN):
        """**Arguments:**

        - `depth`: floor depth below the rest plane (the floor is `y = −depth`), > 0.
        - `pool`: include the floor and the four walls `x = ±1`, `z = ±1` (static).
        - `floor_relief`: optional `(M, M)` heights added to the floor (sand ripples, see
          `sand_ripples`), cell centres over the pool, bilinear; must stay under the water.
        - `sphere_centers` `(S, 3)` and `sphere_radii` `(S,)`, radii > 0 (world units).
        - `meshes`: a sequence of `(T_i, 3, 3)` vertex arrays (see `load_mesh`), or file paths.
        - `materials`: one `Material` per receiver (pool's five first); default: tiles, walls,
          red balls, grey meshes.
        - `floor_texture`: `(H, W, 3)` array or an image path (read with OpenImageIO);
          default `tile_texture()`.
        - `light_dir`: `(3,)` sun direction (the way light travels), pointing down; normalised.

        `ValueError` naming the argument for an empty scene, non-positive radii, NaN or
        degenerate triangles, missing or non-mesh files, or light pointing upward.
        """
        from .primitives import load_mesh

        check_depth(depth)
        check_light_dir(light_dir)
        centers = np.asarray(sphere_centers, dtype=float).reshape(-1, 3) if np.size(sphere_centers) else np.zeros((0, 3))
        radii = np.asarray(sphere_radii, dtype=float).reshape(-1)
        if centers.shape[0] != radii.shape[0]:
            raise ValueError(f"sphere_centers ({centers.shape[0]}) and sphere_radii ({radii.shape[0]}) must have the same length")
        if not np.all(np.isfinite(centers)):
            raise ValueError("sphere_centers must be finite")
        if radii.size and not np.all(np.isfinite(radii) & (radii > 0)):
            raise ValueError(f"sphere_radii must be finite and > 0, got {radii}")
        tris, owner = [], []
        for k, m in enumerate(meshes):
            if isinstance(m, (str, os.PathLike)):
                t = load_mesh(m)
            else:
                t = check_triangles(f"meshes[{k}]", m)
            tris.append(t)
            owner.append(np.full(t.shape[0], k, np.int32))
        if not pool and not radii.size and not tris:
            raise ValueError("the scene is empty: pool=False and no sphere_centers/meshes; nothing can receive light")
        relief = None
        if floor_relief is not None:
            if not pool:
                raise ValueError("floor_relief needs pool=True (it shapes the pool's floor)")
            relief = np.asarray(floor_relief, dtype=float)
            if relief.ndim != 2 or relief.shape[0] != relief.shape[1] or relief.shape[0] < 2:
                raise ValueError(f"floor_relief must be a square (M, M) array, M >= 2, got shape {relief.shape}")
            if not np.all(np.isfinite(relief)):
                raise ValueError("floor_relief must be finite")
            if np.max(relief) >= float(depth):
                raise ValueError(f"floor_relief rises to {np.max(relief):.4g}, at or above the water (depth {float(depth):.4g})")
            relief = jnp.asarray(relief)
        n_receivers = (len(POOL_RECEIVERS) if pool else 0) + radii.size + len(tris)
        if materials is None:
            specs = ([_TILE] + [_WALL] * 4 if pool else []) + [_BALL] * radii.size + [_MESH] * len(tris)
            materials = [Material(*spec) for spec in specs]
        materials = list(materials)
        if len(materials) != n_receivers or not all(isinstance(m, Material) for m in materials):
            raise ValueError(f"materials must be {n_receivers} Material objects (one per receiver), got {len(materials)}")
        if floor_texture is None:
            floor_texture = tile_texture()
        elif isinstance(floor_texture, (str, os.PathLike)):
            from ..image import read_image

            floor_texture = read_image(floor_texture)
        tex = np.asarray(floor_texture, dtype=np.float32)
        if tex.ndim == 2:
            tex = np.repeat(tex[..., None], 3, axis=-1)
        if tex.ndim != 3 or tex.shape[2] not in (3, 4) or not np.all(np.isfinite(tex)):
            raise ValueError(f"floor_texture must be a finite (H, W, 3) image, got shape {tex.shape}")
        light = np.asarray(light_dir, dtype=float)
        self.depth = jnp.asarray(float(depth))
        self.floor_relief = relief
        self.sphere_centers = jnp.asarray(centers)
        self.sphere_radii = jnp.asarray(radii)
        self.triangles = jnp.asarray(np.concatenate(tris) if tris else np.zeros((0, 3, 3)))
        self.triangle_mesh = jnp.asarray(np.concatenate(owner) if owner else np.zeros((0,), np.int32))
        self.albedo = jnp.stack([m.albedo for m in materials]) if materials else jnp.zeros((0, 3))
        self.specular = jnp.stack([m.specular for m in materials]) if materials else jnp.zeros((0,))
        self.shininess = jnp.stack([m.shininess for m in materials]) if materials else jnp.zeros((0,))
        self.floor_texture = jnp.asarray(tex[..., :3])
        self.light_dir = jnp.asarray(light / np.linalg.norm(light))
        self.pool = bool(pool)
        self.n_meshes = len(tris)

    @property
    def object_offset(self) -> int:
        """Receiver index of the first sphere (5 with the pool, else 0)."""
        return len(POOL_RECEIVERS) if self.pool else 0

    @property
    def n_receivers(self) -> int:
        return self.object_offset + self.sphere_radii.shape[0] + self.n_meshes

    def receiver_names(self) -> tuple[str, ...]:
        """Names of the receivers in index order (the caustic map's leading axis)."""
        pool = POOL_RECEIVERS if self.pool else ()
        return pool + tuple(f"sphere {k}" for k in range(self.sphere_radii.shape[0])) + tuple(
            f"mesh {k}" for k in range(self.n_meshes))

    def floor_clearance(self):
        """Depth of the floor's highest point below the rest plane (concrete), or `None` when
        traced (inside jit/grad)."""
        d = concrete(self.depth)
        relief = 0.0 if self.floor_relief is None else concrete(jnp.max(self.floor_relief))
        if d is None or relief is None:
            return None
        return float(d) - float(relief)


def default_scene(*, depth=1.0, ball_center=(0.25, -0.12, -0.15), ball_radius=0.25,
                  light_dir=DEFAULT_SUN, floor_texture=None) -> Scene:
    """The paper's Fig. 1: a tiled pool of `depth` 1, a beach ball of radius 0.25 floating
    partly under water (its centre 0.12 below the rest plane), the sun from an angle
    (`(0.3, −1, 0.2)`, normalised)."""
    return Scene(depth=depth, sphere_centers=[ball_center], sphere_radii=[ball_radius],
                 floor_texture=floor_texture, light_dir=light_dir)
