"""A `jaxcaustics.scene.Scene` as triangles for the rasteriser, and exact surface attributes.

The rasteriser decides visibility; shading then needs, per pixel, the receiver it sees, the
world point, the exact normal and the material. Triangles carry their receiver index
(`Scene.receiver_names()` order) so that normals come from the exact primitive (a sphere's
normal from its centre, not from the icosphere's facets), and the floor's albedo from its
texture at the exact `(x, z)`.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from jaxcaustics.scene import Scene
from jaxcaustics.scene.intersect import bilinear

from .mesh import icosphere

RIM = 0.1
"""Height of the pool's walls above the rest water plane, world units."""

DECK = -2
"""Receiver index of the deck: the ground around the pool at the rim's height (the pool is
sunk into it, so the walls' outsides are never seen). It is no light receiver of the scene."""

DECK_ALBEDO = (0.62, 0.58, 0.52)
"""The deck's stone colour (linear RGB)."""

DECK_EXTENT = 4.0
"""Half the side of the deck's outer square, world units."""


class SceneMesh(eqx.Module):
    """Triangles of a scene: `vertices` `(V, 3)`, `faces` `(F, 3)` int32, `receiver` `(F,)`
    int32 (the receiver each face belongs to). Built once per scene (static topology)."""

    vertices: jnp.ndarray
    faces: jnp.ndarray
    receiver: jnp.ndarray

    @property
    def empty(self) -> bool:
        """True when no face can cover a pixel (all receivers −1)."""
        return bool(np.all(np.asarray(self.receiver) == -1))


def _quad_grid(corner, du, dv, n):
    """An `n × n`-cell grid of the parallelogram `corner + a·du + b·dv`, `a, b ∈ [0, 1]`."""
    a = np.linspace(0.0, 1.0, n + 1)
    A, B = np.meshgrid(a, a, indexing="ij")
    v = corner + A[..., None] * du + B[..., None] * dv
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    v00 = (i * (n + 1) + j).ravel()
    v01, v10, v11 = v00 + 1, v00 + n + 1, v00 + n + 2
    f = np.concatenate([np.stack([v00, v10, v11], -1), np.stack([v00, v11, v01], -1)])
    return v.reshape(-1, 3), f


def scene_mesh(scene: Scene, *, rim: float = RIM, cells: int = 4, sphere_subdivisions: int = 3,
               above_water_only: bool = False) -> SceneMesh:
    """Triangulate `scene`: the pool's floor and walls (up to `rim` above the water) as
    `cells × cells` grids (big triangles are cheap for the span rasteriser, but a few cells
    keep perspective interpolation well conditioned), spheres as icospheres, meshes as given.

    With `above_water_only`, only faces with a vertex above `y = 0` (what the reflection pass
    can see); where there are none, one degenerate triangle that covers no pixel (`empty`).
    """
    verts, faces, owner = [], [], []

    def add(v, f, k):
        faces.append(np.asarray(f) + sum(len(x) for x in verts))
        verts.append(np.asarray(v, np.float64))
        owner.append(np.full(len(f), k, np.int32))

    d = float(scene.depth)
    if scene.pool:
        add(*_quad_grid(np.array([-1.0, -d, -1.0]), np.array([0.0, 0, 2]), np.array([2.0, 0, 0]), cells), 0)
        h = rim + d
        walls = [  # (corner, along, up), receivers 1..4: x = −1, x = +1, z = −1, z = +1
            (np.array([-1.0, -d, -1.0]), np.array([0.0, 0, 2])),
            (np.array([1.0, -d, -1.0]), np.array([0.0, 0, 2])),
            (np.array([-1.0, -d, -1.0]), np.array([2.0, 0, 0])),
            (np.array([-1.0, -d, 1.0]), np.array([2.0, 0, 0])),
        ]
        for k, (corner, along) in enumerate(walls):
            add(*_quad_grid(corner, along, np.array([0.0, h, 0]), cells), 1 + k)
        e = DECK_EXTENT
        for corner, du, dv in (([-e, rim, -e], [2 * e, 0, 0], [0, 0, e - 1]),  # z < −1
                               ([-e, rim, 1.0], [2 * e, 0, 0], [0, 0, e - 1]),  # z > 1
                               ([-e, rim, -1.0], [e - 1, 0, 0], [0, 0, 2]),  # x < −1
                               ([1.0, rim, -1.0], [e - 1, 0, 0], [0, 0, 2])):  # x > 1
            add(*_quad_grid(np.array(corner, float), np.array(du, float), np.array(dv, float), cells), DECK)
    sv, sf = icosphere(sphere_subdivisions)
    for k in range(scene.sphere_radii.shape[0]):
        c = np.asarray(scene.sphere_centers[k])
        add(c + float(scene.sphere_radii[k]) * sv, sf, scene.object_offset + k)
    tris = np.asarray(scene.triangles)
    if tris.shape[0]:
        owner_mesh = np.asarray(scene.triangle_mesh)
        base = scene.object_offset + scene.sphere_radii.shape[0]
        for m in range(scene.n_meshes):
            t = tris[owner_mesh == m]
            add(t.reshape(-1, 3), np.arange(3 * len(t)).reshape(-1, 3), base + m)
    v = np.concatenate(verts) if verts else np.zeros((0, 3))
    f = np.concatenate(faces).astype(np.int32) if faces else np.zeros((0, 3), np.int32)
    r = np.concatenate(owner) if owner else np.zeros((0,), np.int32)
    if above_water_only and len(f):
        keep = v[f][..., 1].max(axis=1) > 1e-6
        f, r = f[keep], r[keep]
        if not len(f):  # one degenerate triangle far below: it covers no pixel
            v = np.concatenate([v, np.full((1, 3), -1e3)])
            f, r = np.full((1, 3), len(v) - 1, np.int32), np.full((1,), -1, np.int32)
    return SceneMesh(jnp.asarray(v, jnp.result_type(float)), jnp.asarray(f), jnp.asarray(r))


def surface_attributes(scene: Scene, receiver, point, face_normal):
    """Exact normal, albedo, specular and shininess of visible points.

    **Arguments:** `receiver` `(…)` int32 (−1 where nothing is seen); `point` `(…, 3)` world
    positions; `face_normal` `(…, 3)` the rasterised triangle's unit normal (used for meshes).

    **Returns:** `(normal (…, 3), albedo (…, 3), specular (…, 1), shininess (…, 1))`; normals
    are unit, not yet oriented towards the viewer.
    """
    deck = receiver == DECK
    k = jnp.maximum(receiver, 0)
    normal = face_normal
    if scene.pool:
        axis_normals = jnp.array([[0.0, 1, 0], [1.0, 0, 0], [-1.0, 0, 0], [0.0, 0, 1], [0.0, 0, -1]],
                                 point.dtype)
        pool_normal = axis_normals[jnp.clip(k, 0, 4)]
        if scene.floor_relief is not None:
            _, gx, gz = bilinear(scene.floor_relief, point[..., 0], point[..., 2])
            inv = 1.0 / jnp.sqrt(1 + gx * gx + gz * gz)
            relief_normal = jnp.stack([-gx * inv, inv, -gz * inv], -1)
            pool_normal = jnp.where((k == 0)[..., None], relief_normal, pool_normal)
        normal = jnp.where((k < 5)[..., None], pool_normal, normal)
    n_spheres = scene.sphere_radii.shape[0]
    if n_spheres:
        s = jnp.clip(k - scene.object_offset, 0, n_spheres - 1)
        on_sphere = (k >= scene.object_offset) & (k < scene.object_offset + n_spheres)
        sphere_normal = (point - scene.sphere_centers[s]) / scene.sphere_radii[s][..., None]
        normal = jnp.where(on_sphere[..., None], sphere_normal, normal)
    albedo = scene.albedo[k]
    if scene.pool:
        # Tiles on the floor and the walls at one scale: the texture spans 2 world units.
        x, y, z = point[..., 0], point[..., 1], point[..., 2]
        a = jnp.where(k == 0, x, jnp.where(k <= 2, z, x))
        b = jnp.where(k == 0, z, y)
        tex = scene.floor_texture
        th, tw = tex.shape[0], tex.shape[1]
        col = jnp.mod(jnp.floor((a + 1) * 0.5 * tw), tw).astype(jnp.int32)
        row = jnp.mod(jnp.floor((b + 1) * 0.5 * th), th).astype(jnp.int32)
        albedo = jnp.where((k < 5)[..., None], albedo * tex[row, col], albedo)
    up = jnp.zeros_like(normal).at[..., 1].set(1.0)
    normal = jnp.where(deck[..., None], up, normal)
    albedo = jnp.where(deck[..., None], jnp.asarray(DECK_ALBEDO, albedo.dtype), albedo)
    specular = jnp.where(deck, 0.05, scene.specular[k])[..., None]
    shininess = jnp.where(deck, 10.0, scene.shininess[k])[..., None]
    return normal, albedo, specular, shininess
