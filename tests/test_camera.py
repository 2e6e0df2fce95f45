"""Cameras: projection, pixel rays, unprojection to the water plane, mirroring, bad input."""

import jax.numpy as jnp
import numpy as np
import pytest

import render


def _cam(kind="perspective", eye=(0.3, 1.2, 2.5), target=(0.0, -0.2, 0.1), w=40, h=30):
    if kind == "perspective":
        return render.look_at(eye, target, (0, 1, 0), fov_y_deg=50.0, width=w, height=h, near=0.1, far=20.0)
    return render.orthographic(eye, target, (0, 1, 0), half_height=1.5, width=w, height=h, near=0.1, far=20.0)


def _ndc(clip):
    clip = np.asarray(clip)
    return clip[..., :3] / clip[..., 3:]


@pytest.mark.parametrize("kind", ["perspective", "orthographic"])
def test_forward_point_projects_to_image_centre(kind):
    cam = _cam(kind)
    f = np.asarray(cam.forward)
    assert np.allclose(np.linalg.norm(f), 1)
    target_dir = np.array([0.0, -0.2, 0.1]) - np.array([0.3, 1.2, 2.5])
    assert np.allclose(f, target_dir / np.linalg.norm(target_dir))
    for dist in (0.5, 3.0):
        ndc = _ndc(render.project(cam, cam.eye + dist * cam.forward))
        assert np.allclose(ndc[:2], 0, atol=1e-12)
    # Near plane → NDC z = −1, far plane → +1, and linear_depth inverts it.
    for dist, z in ((0.1, -1.0), (20.0, 1.0)):
        ndc = _ndc(render.project(cam, cam.eye + dist * cam.forward))
        assert np.isclose(ndc[2], z, atol=1e-12)
        assert np.isclose(render.linear_depth(cam, ndc[2]), dist, rtol=1e-12)
    assert np.isclose(render.linear_depth(cam, _ndc(render.project(cam, cam.eye + 2.0 * cam.forward))[2]), 2.0)


@pytest.mark.parametrize("kind", ["perspective", "orthographic"])
def test_pixel_ray_round_trip(kind):
    cam = _cam(kind)
    rng = np.random.default_rng(0)
    px, py = rng.uniform(0, cam.width, 20), rng.uniform(0, cam.height, 20)
    origin, direction = render.pixel_ray(cam, px, py)
    assert np.allclose(np.linalg.norm(direction, axis=-1), 1)
    points = origin + 3.0 * direction
    pix = render.clip_to_pixels(cam, render.project(cam, points))
    assert np.allclose(pix[:, 0], px, atol=1e-9) and np.allclose(pix[:, 1], py, atol=1e-9)
    # Image corners: pixel (0, 0) is the top-left corner (NDC x = −1, y = +1).
    o, d = render.pixel_ray(cam, 0.0, 0.0)
    assert np.allclose(_ndc(render.project(cam, o + 2 * d))[:2], [-1, 1])


def test_unproject_to_water_plane():
    cam = _cam()
    px, py = np.array([5.5, 20.0, 33.2]), np.array([25.5, 20.0, 28.0])
    point, hit = render.unproject_to_plane(cam, px, py, y=0.0)
    assert np.all(hit)
    assert np.allclose(point[:, 1], 0, atol=1e-12)
    pix = render.clip_to_pixels(cam, render.project(cam, point))
    assert np.allclose(pix[:, :2], np.stack([px, py], -1), atol=1e-9)
    # A camera looking up from below the plane at the sky never hits a plane below it.
    up = render.look_at((0, -0.5, 0), (0, 1, 0.1), width=8, height=8)
    _, hit = render.unproject_to_plane(up, 4.0, 4.0, y=-2.0)
    assert not bool(hit)
    point, hit = render.unproject_to_plane(up, 4.0, 4.0, y=0.0)
    assert bool(hit) and np.isclose(point[1], 0)


@pytest.mark.parametrize("kind", ["perspective", "orthographic"])
@pytest.mark.parametrize("plane_y", [0.0, -0.3])
def test_mirror_camera_maths(kind, plane_y):
    cam = _cam(kind)
    m = render.mirror(cam, plane_y)
    e = np.asarray(cam.eye)
    assert np.allclose(m.eye, [e[0], 2 * plane_y - e[1], e[2]])
    assert np.isclose(float(m.handedness), -1) and np.isclose(float(cam.handedness), 1)
    rng = np.random.default_rng(1)
    p = rng.normal(size=(10, 3))
    reflected = p * [1, -1, 1] + [0, 2 * plane_y, 0]
    # The mirrored camera sees any point where the original sees its reflection.
    assert np.allclose(render.project(m, p), render.project(cam, reflected), atol=1e-12)
    twice = render.mirror(m, plane_y)
    assert np.allclose(twice.eye, cam.eye) and np.allclose(twice.rotation, cam.rotation)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(width=0), "width"),
        (dict(height=0), "height"),
        (dict(width=3.5), "width"),
        (dict(up=(0.0, 0.0, -1.0), target=(0.0, 0.0, -5.0), eye=(0.0, 0.0, 0.0)), "up"),
        (dict(up=(0.0, 0.0, 0.0)), "up"),
        (dict(target=(0.3, 1.2, 2.5)), "eye and target"),
        (dict(near=0.0), "near"),
        (dict(near=-1.0), "near"),
        (dict(near=5.0, far=5.0), "near"),
        (dict(fov_y_deg=0.0), "fov_y_deg"),
        (dict(fov_y_deg=180.0), "fov_y_deg"),
        (dict(eye=(0.0, np.nan, 1.0)), "eye"),
    ],
)
def test_bad_camera_input(kwargs, name):
    args = dict(eye=(0.3, 1.2, 2.5), target=(0.0, 0.0, 0.0), up=(0, 1, 0), fov_y_deg=45.0, width=8, height=8,
                near=0.1, far=10.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        render.look_at(args.pop("eye"), args.pop("target"), args.pop("up"), **args)


def test_bad_orthographic_input():
    with pytest.raises(ValueError, match="half_height"):
        render.orthographic((0, 1, 0), (0, 0, 0), (0, 0, 1), half_height=0.0, width=4, height=4)
    with pytest.raises(ValueError, match="near"):
        render.orthographic((0, 1, 0), (0, 0, 0), (0, 0, 1), width=4, height=4, near=2.0, far=1.0)
    with pytest.raises(ValueError, match="up"):
        render.orthographic((0, 1, 0), (0, 0, 0), (0, 1, 0), width=4, height=4)
    # A negative near plane is fine for an orthographic frame.
    cam = render.orthographic((0, 1, 0), (0, 0, 0), (0, 0, 1), width=4, height=4, near=-1.0, far=1.0)
    assert cam.kind == "orthographic"


def test_camera_parameters_are_array_leaves():
    import jax

    cam = _cam()
    leaves = jax.tree_util.tree_leaves(cam)
    assert len(leaves) == 5 and all(isinstance(x, jnp.ndarray) for x in leaves)
    # Gradient of a projected coordinate with respect to the eye exists and is finite.
    g = jax.grad(lambda c: render.project(c, jnp.array([0.1, 0.0, 0.2]))[0])(cam)
    assert np.all(np.isfinite(g.eye)) and np.any(g.eye != 0)
