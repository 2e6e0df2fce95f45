"""Building blocks of a scene: Phong materials, the tiled floor texture, sand ripples, meshes.

Everything here returns plain arrays (or a small `Material` pytree) that `Scene` holds.
"""

from __future__ import annotations

import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


class Material(eqx.Module):
    """Phong material: `albedo` `(3,)` linear RGB in [0, 1], `specular` scalar ≥ 0 (the
    specular reflectance), `shininess` scalar > 0 (the Phong exponent)."""

    albedo: jax.Array
    specular: jax.Array
    shininess: jax.Array

    def __init__(self, albedo=(0.8, 0.8, 0.8), specular=0.0, shininess=16.0):
        a = np.asarray(albedo, dtype=float)
        if a.shape != (3,) or not np.all(np.isfinite(a)) or np.any(a < 0):
            raise ValueError(f"albedo must be a finite non-negative RGB triple, got {albedo!r}")
        if not (np.ndim(specular) == 0 and np.isfinite(specular) and specular >= 0):
            raise ValueError(f"specular must be a finite scalar >= 0, got {specular!r}")
        if not (np.ndim(shininess) == 0 and np.isfinite(shininess) and shininess > 0):
            raise ValueError(f"shininess must be a finite scalar > 0, got {shininess!r}")
        self.albedo = jnp.asarray(a)
        self.specular = jnp.asarray(float(specular))
        self.shininess = jnp.asarray(float(shininess))


def tile_texture(resolution: int = 256, tiles: int = 8, grout: float = 0.06,
                 color=(0.85, 0.9, 0.95), grout_color=(0.35, 0.4, 0.45)) -> np.ndarray:
    """Procedural pool tiles: `(resolution, resolution, 3)` float32 linear RGB over the floor
    square (row along z), `tiles × tiles` squares separated by grout lines `grout` tiles wide."""
    if int(resolution) != resolution or resolution < 2:
        raise ValueError(f"resolution must be an integer >= 2, got {resolution!r}")
    if int(tiles) != tiles or tiles < 1:
        raise ValueError(f"tiles must be an integer >= 1, got {tiles!r}")
    if not 0 <= grout < 1:
        raise ValueError(f"grout must be in [0, 1), got {grout!r}")
    u = (np.arange(resolution) + 0.5) / resolution * tiles
    f = np.abs(u - np.round(u))
    line = f < grout / 2
    mask = line[:, None] | line[None, :]
    out = np.where(mask[..., None], np.asarray(grout_color), np.asarray(color))
    return out.astype(np.float32)


def sand_ripples(n: int = 64, amplitude: float = 0.03, wavelength: float = 0.3,
                 angle: float = 0.4) -> np.ndarray:
    """A rippled sand floor: `(n, n)` relief heights (world units, added to `y = −depth`) at
    the cell centres over the pool, sinusoidal ripples of `wavelength` along the direction at
    `angle` radians from x, with a slow second harmonic."""
    c = -1.0 + (np.arange(n) + 0.5) * 2.0 / n
    z, x = np.meshgrid(c, c, indexing="ij")
    w = np.cos(angle) * x + np.sin(angle) * z
    k = 2 * np.pi / wavelength
    return amplitude * (np.sin(k * w) + 0.3 * np.sin(0.5 * k * w + 1.0))


def check_triangles(name: str, tris) -> np.ndarray:
    """`tris` as a finite `(T, 3, 3)` float array of non-degenerate triangles, or `ValueError`."""
    t = np.asarray(tris, dtype=float)
    if t.ndim != 3 or t.shape[1:] != (3, 3):
        raise ValueError(f"{name} must be a (T, 3, 3) array of triangle vertices, got shape {t.shape}")
    if t.shape[0] == 0:
        raise ValueError(f"{name} has no triangles")
    bad = ~np.all(np.isfinite(t), axis=(1, 2))
    if np.any(bad):
        raise ValueError(f"{name} has {int(bad.sum())} triangles with NaN/Inf vertices (first: {int(np.argmax(bad))})")
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=-1)
    scale = np.max(np.abs(t)) + 1e-300
    flat = area <= 1e-12 * scale * scale
    if np.any(flat):
        raise ValueError(
            f"{name} has {int(flat.sum())} degenerate (zero-area) triangles (first: {int(np.argmax(flat))})"
        )
    return t


def load_mesh(path, *, scale=1.0, translate=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Read a triangle mesh (OBJ, PLY, STL, … through trimesh) as a `(T, 3, 3)` float array of
    vertices, scaled then translated (world units). `ValueError` naming the file if it is
    missing, unreadable, not a mesh, or has degenerate or non-finite triangles."""
    try:
        import trimesh
    except ImportError as e:  # pragma: no cover - an optional dependency
        raise ImportError("load_mesh needs trimesh (pip install trimesh)") from e
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"mesh file {path!r} does not exist")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # noqa: BLE001 - trimesh raises many kinds
        raise ValueError(f"cannot read mesh file {path!r}: {e}") from e
    faces = getattr(mesh, "faces", None)
    if not isinstance(mesh, trimesh.Trimesh) or faces is None or len(faces) == 0:
        raise ValueError(f"mesh file {path!r} holds no triangle mesh")
    tris = np.asarray(mesh.vertices, dtype=float)[np.asarray(faces)] * scale + np.asarray(translate, float)
    return check_triangles(f"mesh file {path!r}", tris)
