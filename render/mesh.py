"""Triangle meshes for the rasteriser: the water heightfield grid, a box pool, an icosphere.

Faces are `(F, 3)` int32 numpy arrays (static topology: pass them to jitted functions as
arguments, never capture them); vertices are `(V, 3)` world positions.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxcaustics.grid import cell_centers


def grid_faces(n: int) -> np.ndarray:
    """Faces of an `n × n` vertex grid (vertex `i·n + j` is row i, column j): `(2(n−1)², 3)` int32.

    Each cell `(i, j)` is split along its `(i, j)–(i+1, j+1)` diagonal.
    """
    if not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"n must be an integer >= 2, got {n!r}")
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    v00 = (i * n + j).ravel()
    v01, v10, v11 = v00 + 1, v00 + n, v00 + n + 1
    faces = np.stack([np.stack([v00, v10, v11], -1), np.stack([v00, v11, v01], -1)], axis=1)
    return faces.reshape(-1, 3).astype(np.int32)


def grid_vertices(height) -> jnp.ndarray:
    """Water-surface vertices from heights `(N, N)` at the pool's cell centres: `(N·N, 3)`.

    Vertex `i·N + j` is `(x_j, height[i, j], z_i)` with `x_j = −1 + (j + 0.5)·2/N` (DESIGN.md).
    Differentiable with respect to `height`.
    """
    height = jnp.asarray(height)
    if height.ndim != 2 or height.shape[0] != height.shape[1]:
        raise ValueError(f"height must be a square (N, N) array, got shape {height.shape}")
    n = height.shape[0]
    c = cell_centers(n, height.dtype)
    z, x = jnp.meshgrid(c, c, indexing="ij")
    return jnp.stack([x, height, z], axis=-1).reshape(-1, 3)


def grid_mesh(height) -> tuple[jnp.ndarray, np.ndarray]:
    """`(vertices (N·N, 3), faces (2(N−1)², 3))` of the heightfield `height` `(N, N)`."""
    return grid_vertices(height), grid_faces(jnp.shape(height)[0])


def box_pool(half_size: float = 1.0, floor_y: float = -1.0, rim_y: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """An open box (floor and four walls, no lid): `(8, 3)` vertices, `(10, 3)` faces."""
    s = half_size
    v = np.array([[x, y, z] for y in (floor_y, rim_y) for z in (-s, s) for x in (-s, s)], np.float32)
    # bottom 0..3 (x fastest, then z), top 4..7
    faces = np.array([[0, 1, 3], [0, 3, 2],  # floor
                      [0, 4, 5], [0, 5, 1],  # z = -s
                      [2, 3, 7], [2, 7, 6],  # z = +s
                      [0, 2, 6], [0, 6, 4],  # x = -s
                      [1, 5, 7], [1, 7, 3]],  # x = +s
                     np.int32)
    return v, faces


def icosphere(subdivisions: int = 3, center=(0.0, 0.0, 0.0), radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A geodesic sphere: `20·4^subdivisions` faces (1280 at 3), vertices `(V, 3)`."""
    t = (1 + 5 ** 0.5) / 2
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
         (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
         (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5),
         (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    faces = f
    for _ in range(subdivisions):
        cache: dict = {}

        def mid(a, b):
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    vertices = np.asarray(verts) * radius + np.asarray(center, float)
    return vertices.astype(np.float32), np.asarray(faces, np.int32)
