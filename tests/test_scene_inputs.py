"""Scenes: construction, floors and meshes through caustic_map, and bad input."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxcaustics as jc
from jaxcaustics.scene import (
    Material, Scene, caustic_flux, caustic_map, default_scene, environment_map, load_mesh,
    sand_ripples, tile_texture,
)

TETRA = np.array([
    [[-0.3, -0.8, -0.3], [0.3, -0.8, -0.3], [0.0, -0.8, 0.3]],
    [[-0.3, -0.8, -0.3], [0.3, -0.8, -0.3], [0.0, -0.4, 0.0]],
    [[0.3, -0.8, -0.3], [0.0, -0.8, 0.3], [0.0, -0.4, 0.0]],
    [[0.0, -0.8, 0.3], [-0.3, -0.8, -0.3], [0.0, -0.4, 0.0]],
])


def test_default_scene_is_the_papers_pool():
    s = default_scene()
    assert s.receiver_names() == ("floor", "wall -x", "wall +x", "wall -z", "wall +z", "sphere 0")
    c, r = np.asarray(s.sphere_centers[0]), float(s.sphere_radii[0])
    assert c[1] - r < 0 < c[1] + r  # through the surface
    assert float(s.depth) == 1.0 and s.floor_texture.shape[-1] == 3
    np.testing.assert_allclose(np.linalg.norm(np.asarray(s.light_dir)), 1.0)
    assert float(s.light_dir[0]) != 0  # from an angle
    assert s.albedo.shape == (6, 3) and s.specular.shape == (6,) and s.shininess.shape == (6,)


def test_floor_texture_from_file(tmp_path):
    tex = tile_texture(16, tiles=2)
    path = tmp_path / "tiles.png"
    jc.write_image(path, tex)
    s = Scene(floor_texture=path)
    np.testing.assert_allclose(np.asarray(s.floor_texture), tex, atol=1 / 255)


def test_sand_floor_and_mesh_through_caustic_map():
    n = r = 16
    scene = Scene(light_dir=(0, -1, 0), floor_relief=sand_ripples(16, 0.03), meshes=[TETRA])
    maps = np.asarray(caustic_map(jnp.zeros((n, n)), scene, resolution=r))
    assert maps.shape == (6, r, r)
    np.testing.assert_allclose(maps[0] + maps[5], 1.0, atol=1e-12)  # floor or the mesh, lit once
    assert maps[5].sum() > 10  # the mesh's shadow on the floor is its own light
    x, z = jc.mesh(n, jnp.float64)
    h = 0.01 * jnp.cos(3 * x) * jnp.cos(2 * z)
    entering, landed = caustic_flux(h, scene, resolution=r)
    np.testing.assert_allclose(float(jnp.sum(landed)), float(entering), rtol=1e-9)
    march = caustic_map(h, scene, resolution=r, method="march", environment=environment_map(scene, 4 * r))
    assert np.all(np.isfinite(np.asarray(march)))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(pool=False), "empty"),
        (dict(sphere_centers=[(0, -0.5, 0)], sphere_radii=[0.0]), "sphere_radii"),
        (dict(sphere_centers=[(0, -0.5, 0)], sphere_radii=[-1.0]), "sphere_radii"),
        (dict(sphere_centers=[(0, -0.5, 0), (0, 0, 0)], sphere_radii=[0.1]), "same length"),
        (dict(sphere_centers=[(np.nan, -0.5, 0)], sphere_radii=[0.1]), "sphere_centers"),
        (dict(meshes=[np.full((1, 3, 3), np.nan)]), "NaN"),
        (dict(meshes=[np.zeros((1, 3, 3))]), "degenerate"),
        (dict(meshes=[np.zeros((3, 3))]), r"\(T, 3, 3\)"),
        (dict(light_dir=(0.0, 1.0, 0.0)), "light_dir"),
        (dict(light_dir=(1.0, 0.0, 0.0)), "light_dir"),
        (dict(depth=0.0), "depth"),
        (dict(floor_relief=np.full((4, 4), 2.0)), "floor_relief"),
        (dict(materials=[Material()]), "materials"),
        (dict(floor_texture=np.zeros((4, 4, 2))), "floor_texture"),
    ],
)
def test_bad_scenes(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Scene(**kwargs)


def test_bad_mesh_files(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_mesh(tmp_path / "missing.obj")
    junk = tmp_path / "junk.obj"
    junk.write_text("this is not a mesh\n")
    with pytest.raises(ValueError, match="junk.obj"):
        load_mesh(junk)
    with pytest.raises(ValueError, match="missing.ply"):
        Scene(meshes=[tmp_path / "missing.ply"])


def test_bad_caustic_map_arguments():
    s = default_scene()
    h = jnp.zeros((8, 8))
    with pytest.raises(ValueError, match="light_dir"):
        caustic_map(h, s, light_dir=(0.0, 1.0, 0.0))
    with pytest.raises(ValueError, match="method"):
        caustic_map(h, s, method="bogus")
    with pytest.raises(ValueError, match="height"):
        caustic_map(jnp.zeros((8, 4)), s)
    with pytest.raises(ValueError, match="height"):
        caustic_map(h.at[0, 0].set(jnp.nan), s)
    with pytest.raises(ValueError, match="ior"):
        caustic_map(h, s, ior=0.5)
    with pytest.raises(ValueError, match="resolution"):
        caustic_map(h, s, resolution=1)
    with pytest.raises(ValueError, match="floor"):
        caustic_map(h - 2.0, s)
    with pytest.raises(ValueError, match="steps"):
        caustic_map(h, s, method="march", steps=0)
    with pytest.raises(ValueError, match="environment"):
        caustic_map(h, s, environment=environment_map(s, 8))  # exact method takes none
    with pytest.raises(ValueError, match="channel"):
        caustic_map(h, s, method="march", environment=environment_map(s, 8), ior=jnp.array([1.33, 1.333, 1.34]))


def test_physics_changes_do_not_recompile():
    import equinox as eqx

    from jaxcaustics.scene.caustic_map import _caustic_map_jit

    s = default_scene()
    h = jnp.zeros((8, 8))
    caustic_map(h, s, resolution=8)
    before = _caustic_map_jit._cache_size()
    moved = eqx.tree_at(lambda sc: sc.sphere_centers, s, s.sphere_centers + 0.05)
    caustic_map(h + 0.001, moved, resolution=8, light_dir=(0.2, -1.0, 0.1), ior=1.34)
    assert _caustic_map_jit._cache_size() == before


def test_mismatched_environment_and_scene_type():
    s = default_scene()
    h = jnp.zeros((8, 8))
    env = environment_map(s, 8)
    with pytest.raises(ValueError, match="another light_dir or ior"):
        caustic_map(h, s, method="march", environment=env, light_dir=(0.0, -1.0, 0.0))
    with pytest.raises(ValueError, match="another light_dir or ior"):
        caustic_map(h, s, method="march", environment=env, ior=1.5)
    with pytest.raises(TypeError, match="Scene"):
        caustic_map(h, {"depth": 1.0})
