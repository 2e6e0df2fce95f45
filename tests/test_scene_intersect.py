"""Exact ray intersection with the scene's primitives, against analytic answers."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxcaustics.scene import Scene, default_scene, intersect, load_mesh, sand_ripples
import importlib

ix = importlib.import_module("jaxcaustics.scene.intersect")


def vec(*c):
    return tuple(jnp.asarray(a, jnp.float64) for a in c)


def unit(*c):
    n = np.linalg.norm(c)
    return vec(*(np.asarray(c) / n))


def test_sphere_outside_inside_miss():
    c, r = vec(0.0, 0.0, 0.0), 0.5
    s, hit = ix.sphere(vec(0.3, 2.0, 0.0), vec(0.0, -1.0, 0.0), c, r)
    assert hit and abs(float(s) - (2.0 - 0.4)) < 1e-14  # √(0.25 − 0.09) = 0.4
    s, hit = ix.sphere(vec(0.0, 0.1, 0.0), vec(0.0, -1.0, 0.0), c, r)
    assert hit and abs(float(s) - 0.6) < 1e-14  # from inside: the exit root
    _, hit = ix.sphere(vec(0.6, 2.0, 0.0), vec(0.0, -1.0, 0.0), c, r)
    assert not hit
    _, hit = ix.sphere(vec(0.0, 2.0, 0.0), vec(0.0, 1.0, 0.0), c, r)  # behind the ray
    assert not hit


def test_triangle_barycentrics_and_edges():
    v0, v1, v2 = vec(0.0, -0.5, 0.0), vec(1.0, -0.5, 0.0), vec(0.0, -0.5, 1.0)
    s, hit, u, v = ix.triangle(vec(0.2, 1.0, 0.3), vec(0.0, -1.0, 0.0), v0, v1, v2)
    assert hit and abs(float(s) - 1.5) < 1e-14
    np.testing.assert_allclose([float(u), float(v)], [0.2, 0.3], atol=1e-14)
    _, hit, _, _ = ix.triangle(vec(0.6, 1.0, 0.6), vec(0.0, -1.0, 0.0), v0, v1, v2)
    assert not hit  # u + v > 1


def test_box_walls_from_inside():
    d = unit(1.0, -0.1, -0.5)
    sx, wx, sz, wz = ix.box_walls(vec(0.2, -0.3, 0.1), d)
    assert int(wx) == 1 and int(wz) == 0
    np.testing.assert_allclose(float(sx), 0.8 / float(d[0]), rtol=1e-14)
    np.testing.assert_allclose(float(sz), -1.1 / float(d[2]), rtol=1e-14)


def test_scene_nearest_hit_receivers_and_normals():
    scene = Scene(sphere_centers=[(0.0, -0.5, 0.0)], sphere_radii=[0.25])
    o = vec([0.0, 0.5, 0.9, 0.0], [0.5, 0.5, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0])
    d = unit(0.0, -1.0, 0.0)
    d = tuple(jnp.broadcast_to(a, (4,)) for a in d)
    d = (d[0].at[3].set(1.0), d[1].at[3].set(0.0), d[2])  # last ray: along +x to the wall
    hit = intersect(scene, o, d)
    np.testing.assert_array_equal(np.asarray(hit.receiver), [5, 0, 0, 2])
    np.testing.assert_allclose(np.asarray(hit.s), [0.75, 1.5, 1.0, 1.0], atol=1e-14)
    np.testing.assert_allclose(np.asarray(hit.normal[1])[:3], [1.0, 1.0, 1.0], atol=1e-14)
    np.testing.assert_allclose(float(hit.normal[0][3]), -1.0)  # wall x = +1 faces into the pool
    np.testing.assert_allclose(np.asarray(hit.uv[0])[1:3], [0.75, 0.95], atol=1e-14)


def test_heightfield_floor_hit_is_on_the_surface_and_first():
    relief = jnp.asarray(sand_ripples(32, amplitude=0.05, wavelength=0.2))
    rng = np.random.default_rng(0)
    m = 64
    o = vec(rng.uniform(-0.8, 0.8, m), np.zeros(m), rng.uniform(-0.8, 0.8, m))
    dx, dz = rng.uniform(-0.4, 0.4, m), rng.uniform(-0.4, 0.4, m)
    norm = np.sqrt(dx**2 + 1 + dz**2)
    d = vec(dx / norm, -1 / norm, dz / norm)
    s, hit, _ = ix.heightfield(o, d, -1.0, relief)
    assert np.all(np.asarray(hit))
    floor = lambda s: np.asarray(o[1] + s * d[1]) - (-1.0 + np.asarray(ix.bilinear(relief, o[0] + s * d[0], o[2] + s * d[2])[0]))  # noqa: E731
    np.testing.assert_allclose(floor(s), 0.0, atol=1e-12)
    for frac in np.linspace(0.0, 0.999, 400):
        assert np.all(floor(frac * s) > 0)  # nothing nearer: the first hit


def test_heightfield_gradient_is_the_implicit_one():
    relief = jnp.asarray(sand_ripples(16, amplitude=0.05, wavelength=0.3))
    o, d = vec(0.13, 0.0, -0.21), unit(0.2, -1.0, 0.1)

    def s_of(offset, ox):
        return ix.heightfield((ox, o[1], o[2]), d, -1.0, relief + offset)[0]

    check_grads(s_of, (jnp.asarray(0.0), jnp.asarray(0.13)), order=1, modes=("fwd", "rev"),
                eps=1e-6, atol=1e-5, rtol=1e-5)
    # Raising the floor by δ changes s by δ / g'(s), g(s) = y(s) − floor(x(s), z(s)).
    _, _, (gx, gz) = ix.heightfield(o, d, -1.0, relief)
    slope = float(d[1] - gx * d[0] - gz * d[2])
    assert abs(float(gx)) > 0.1  # a sloped spot: not the flat floor's 1/d_y
    np.testing.assert_allclose(jax.grad(s_of)(0.0, 0.13), 1.0 / slope, rtol=1e-8)


def test_sphere_hit_gradient_in_the_centre():
    scene = default_scene()

    def s_of_center(c):
        sc = eqx.tree_at(lambda s: s.sphere_centers, scene, c[None])
        return intersect(sc, vec(0.25, 1.0, -0.15), vec(0.0, -1.0, 0.0)).s

    c = scene.sphere_centers[0]
    g = jax.grad(s_of_center)(c)
    np.testing.assert_allclose(np.asarray(g), [0.0, -1.0, 0.0], atol=1e-12)


def test_mesh_from_file_and_arrays(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    quad = trimesh.Trimesh(vertices=[[-0.5, -0.4, -0.5], [0.5, -0.4, -0.5], [0.5, -0.4, 0.5], [-0.5, -0.4, 0.5]],
                           faces=[[0, 1, 2], [0, 2, 3]])
    path = tmp_path / "quad.ply"
    quad.export(path)
    tris = load_mesh(path)
    assert tris.shape == (2, 3, 3)
    scene = Scene(meshes=[tris])
    hit = intersect(scene, vec([0.1, 0.7], [0.5, 0.5], [0.2, 0.0]), vec(0.0, -1.0, 0.0))
    np.testing.assert_array_equal(np.asarray(hit.receiver), [5, 0])  # mesh 0, then the floor
    np.testing.assert_allclose(np.asarray(hit.s), [0.9, 1.5], atol=1e-14)
    np.testing.assert_allclose(np.asarray(hit.normal[1]), [1.0, 1.0], atol=1e-14)
