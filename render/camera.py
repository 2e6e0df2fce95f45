"""Cameras: perspective and orthographic views, projection to clip space, pixel rays, mirroring.

Conventions (see DESIGN.md): world y up, right-handed. Camera space is OpenGL's: the camera
looks along −z, x right, y up. Clip coordinates follow OpenGL too: a point is visible when
`−w ≤ x, y, z ≤ w`; NDC depth `z/w` is −1 at the near plane and +1 at the far plane.

Pixels: an image is `(H, W, C)`, row 0 at the top. Continuous pixel coordinates `(px, py)`
run over `[0, W] × [0, H]`; the centre of pixel `[i, j]` (row i, column j) is
`(px, py) = (j + 0.5, i + 0.5)`. NDC `x = 2·px/W − 1`, `y = 1 − 2·py/H`.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from jaxcaustics._checks import concrete

PERSPECTIVE = "perspective"
ORTHOGRAPHIC = "orthographic"


class Camera(eqx.Module):
    """A pinhole (perspective) or orthographic camera with its image size.

    **Fields:**
    - `eye`: `(3,)` camera position, world units.
    - `rotation`: `(3, 3)` world-to-camera rotation; its rows are the camera's right, up and
      back (= −forward) axes in world coordinates. A mirrored camera (`mirror`) has a
      reflection here (determinant −1).
    - `scale`: `()` perspective: `tan(fov_y / 2)`; orthographic: half the view height, world units.
    - `near`, `far`: `()` clip distances along the view direction, world units.
    - `kind` (static): `"perspective"` or `"orthographic"`.
    - `width`, `height` (static): image size in pixels.
    """

    eye: jnp.ndarray
    rotation: jnp.ndarray
    scale: jnp.ndarray
    near: jnp.ndarray
    far: jnp.ndarray
    kind: str = eqx.field(static=True)
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)

    @property
    def aspect(self) -> float:
        """Width / height of the image (a Python float: the image size is static)."""
        return self.width / self.height

    @property
    def forward(self) -> jnp.ndarray:
        """`(3,)` unit view direction in world coordinates."""
        return -self.rotation[2]

    @property
    def handedness(self) -> jnp.ndarray:
        """`()` +1 for an ordinary camera, −1 for a mirrored one (screen winding is reversed)."""
        return jnp.sign(jnp.linalg.det(self.rotation))


def _check_image_size(width, height) -> tuple[int, int]:
    for name, v in (("width", width), ("height", height)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name} must be an integer >= 1 (pixels), got {v!r}")
    return int(width), int(height)


def _frame(eye, target, up):
    """World-to-camera rotation rows (right, up, back) from a look-at triple, with checks."""
    eye, target, up = (jnp.asarray(a, dtype=jnp.result_type(float)) for a in (eye, target, up))
    for name, a in (("eye", eye), ("target", target), ("up", up)):
        if a.shape != (3,):
            raise ValueError(f"{name} must have shape (3,), got {a.shape}")
        c = concrete(a)
        if c is not None and not np.all(np.isfinite(c)):
            raise ValueError(f"{name} must be finite, got {c}")
    ce, ct, cu = concrete(eye), concrete(target), concrete(up)
    if ce is not None and ct is not None:
        dist = np.linalg.norm(ct - ce)
        if dist <= 1e-12 * max(1.0, np.linalg.norm(ce)):
            raise ValueError(f"eye and target must differ, both are {ce}")
        if cu is not None:
            f = (ct - ce) / dist
            un = np.linalg.norm(cu)
            if un == 0 or np.linalg.norm(np.cross(f, cu / un)) < 1e-6:
                raise ValueError(f"up {cu} must not be zero or parallel to the view direction {f}")
    forward = (target - eye) / jnp.linalg.norm(target - eye)
    right = jnp.cross(forward, up)
    right = right / jnp.linalg.norm(right)
    true_up = jnp.cross(right, forward)
    return eye, jnp.stack([right, true_up, -forward])


def _check_clip(near, far, *, positive_near: bool):
    cn, cf = concrete(near), concrete(far)
    if cn is not None and (not np.all(np.isfinite(cn)) or (positive_near and np.any(cn <= 0))):
        bound = "> 0 and finite" if positive_near else "finite"
        raise ValueError(f"near must be {bound}, got {cn}")
    if cf is not None and not np.all(np.isfinite(cf)):
        raise ValueError(f"far must be finite, got {cf}")
    if cn is not None and cf is not None and np.any(cn >= cf):
        raise ValueError(f"near must be < far, got near={cn}, far={cf}")


def look_at(eye, target, up=(0.0, 1.0, 0.0), *, fov_y_deg=45.0, width: int, height: int,
            near=0.05, far=100.0) -> Camera:
    """A perspective camera at `eye` looking at `target`.

    **Arguments:**
    - `eye`, `target`, `up`: `(3,)` world positions / direction (up need not be orthogonal to
      the view direction, but not parallel to it).
    - `fov_y_deg`: vertical field of view in degrees, in (0, 180).
    - `width`, `height`: image size in pixels (static).
    - `near`, `far`: clip distances, world units, `0 < near < far`.

    **Returns:** a `Camera` of kind `"perspective"`. Raises `ValueError` naming the argument
    for a zero-size image, eye == target, a degenerate up vector, bad near/far or fov.
    """
    width, height = _check_image_size(width, height)
    cfov = concrete(fov_y_deg)
    if cfov is not None and not (np.all(np.isfinite(cfov)) and np.all((cfov > 0) & (cfov < 180))):
        raise ValueError(f"fov_y_deg must be in (0, 180) degrees, got {cfov}")
    _check_clip(near, far, positive_near=True)
    eye, rotation = _frame(eye, target, up)
    dtype = eye.dtype
    scale = jnp.tan(jnp.deg2rad(jnp.asarray(fov_y_deg, dtype)) / 2)
    return Camera(eye, rotation, scale, jnp.asarray(near, dtype), jnp.asarray(far, dtype),
                  PERSPECTIVE, width, height)


def orthographic(eye, target, up=(0.0, 1.0, 0.0), *, half_height=1.0, width: int, height: int,
                 near=0.0, far=100.0) -> Camera:
    """An orthographic camera at `eye` looking at `target`.

    **Arguments:**
    - `eye`, `target`, `up`: as for `look_at`.
    - `half_height`: half the view height, world units (> 0); the half width is
      `half_height · width / height`.
    - `width`, `height`: image size in pixels (static).
    - `near`, `far`: clip distances along the view direction from `eye`, world units; any
      finite `near < far` (a negative near plane lies behind the eye).

    **Returns:** a `Camera` of kind `"orthographic"`.
    """
    width, height = _check_image_size(width, height)
    ch = concrete(half_height)
    if ch is not None and not (np.all(np.isfinite(ch)) and np.all(ch > 0)):
        raise ValueError(f"half_height must be > 0 and finite, got {ch}")
    _check_clip(near, far, positive_near=False)
    eye, rotation = _frame(eye, target, up)
    dtype = eye.dtype
    return Camera(eye, rotation, jnp.asarray(half_height, dtype), jnp.asarray(near, dtype),
                  jnp.asarray(far, dtype), ORTHOGRAPHIC, width, height)


def _rotate(rotation, v):
    """`v @ rotation.T` for `(..., 3)` vectors, written out (an XLA CPU matmul with a
    3-long contraction is ~6× slower than the elementwise form)."""
    return jnp.stack([v[..., 0] * rotation[j, 0] + v[..., 1] * rotation[j, 1] + v[..., 2] * rotation[j, 2]
                      for j in range(3)], axis=-1)


def to_camera_space(camera: Camera, points) -> jnp.ndarray:
    """World points `(..., 3)` → camera-space points `(..., 3)` (camera looks along −z)."""
    return _rotate(camera.rotation, jnp.asarray(points) - camera.eye)


def project(camera: Camera, points) -> jnp.ndarray:
    """World points `(..., 3)` → OpenGL clip coordinates `(..., 4)` (x, y, z, w).

    Perspective: `w` is the distance in front of the camera along the view direction;
    orthographic: `w = 1`. NDC `z/w` maps near → −1 and far → +1.
    """
    p = to_camera_space(camera, points)
    n, f = camera.near, camera.far
    x = p[..., 0] / (camera.aspect * camera.scale)
    y = p[..., 1] / camera.scale
    if camera.kind == PERSPECTIVE:
        z = (f + n) / (n - f) * p[..., 2] + 2 * f * n / (n - f)
        w = -p[..., 2]
    else:
        z = (-2 * p[..., 2] - (f + n)) / (f - n)
        w = jnp.ones_like(x)
    return jnp.stack([x, y, z, w], axis=-1)


def clip_to_pixels(camera_or_size, clip) -> jnp.ndarray:
    """Clip coordinates `(..., 4)` → continuous pixel coordinates and NDC depth `(..., 3)`.

    `camera_or_size` is a `Camera` or a `(width, height)` pair. Returns `(px, py, z/w)`.
    """
    width, height = _size(camera_or_size)
    clip = jnp.asarray(clip)
    x, y, z = (clip[..., k] / clip[..., 3] for k in range(3))
    return jnp.stack([(x * 0.5 + 0.5) * width, (0.5 - y * 0.5) * height, z], axis=-1)


def _size(camera_or_size) -> tuple[int, int]:
    if isinstance(camera_or_size, Camera):
        return camera_or_size.width, camera_or_size.height
    width, height = camera_or_size
    return _check_image_size(width, height)


def pixel_ray(camera: Camera, px, py) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The world ray through continuous pixel coordinates `(px, py)` (any broadcastable shape).

    Pixel `[i, j]`'s centre is `(j + 0.5, i + 0.5)`.

    **Returns:** `(origin, direction)`, each `(..., 3)`; `direction` is a unit vector. A
    perspective ray starts at the eye; an orthographic ray starts on the plane through the eye
    orthogonal to the view direction.
    """
    px, py = jnp.broadcast_arrays(jnp.asarray(px, camera.eye.dtype), jnp.asarray(py, camera.eye.dtype))
    x = (2 * px / camera.width - 1) * camera.aspect * camera.scale
    y = (1 - 2 * py / camera.height) * camera.scale
    if camera.kind == PERSPECTIVE:
        d = _rotate(camera.rotation.T, jnp.stack([x, y, -jnp.ones_like(x)], axis=-1))
        direction = d / jnp.sqrt(d[..., 0:1] ** 2 + d[..., 1:2] ** 2 + d[..., 2:3] ** 2)
        origin = jnp.broadcast_to(camera.eye, direction.shape)
    else:
        origin = camera.eye + _rotate(camera.rotation.T, jnp.stack([x, y, jnp.zeros_like(x)], axis=-1))
        direction = jnp.broadcast_to(camera.forward, origin.shape)
    return origin, direction


def unproject_to_plane(camera: Camera, px, py, y=0.0) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Where the ray through pixel coordinates `(px, py)` meets the horizontal plane at height `y`.

    **Returns:** `(point, hit)`: `point` `(..., 3)` world position (NaN where there is no hit),
    `hit` `(...,)` bool, true where the plane lies in front of the camera.
    """
    origin, direction = pixel_ray(camera, px, py)
    dy = direction[..., 1]
    safe = jnp.where(dy == 0, 1.0, dy)
    t = (y - origin[..., 1]) / safe
    hit = (dy != 0) & (t > 0)
    point = origin + t[..., None] * direction
    return jnp.where(hit[..., None], point, jnp.nan), hit


def mirror(camera: Camera, plane_y=0.0) -> Camera:
    """The camera reflected about the horizontal plane `y = plane_y` (the reflection pass).

    Rendering any scene with the mirrored camera gives exactly the image of the scene reflected
    about the plane seen by the original camera, pixel for pixel (so a reflection texture is
    sampled at the same viewport position). The mirrored eye is `(x, 2·plane_y − y, z)`; the
    rotation becomes a reflection (determinant −1), so screen-space winding is reversed. The
    rasteriser does no back-face culling, so this needs no special handling.
    """
    flip = jnp.asarray([1.0, -1.0, 1.0], camera.eye.dtype)
    eye = camera.eye * flip + jnp.asarray([0.0, 2.0, 0.0], camera.eye.dtype) * plane_y
    return Camera(eye, camera.rotation * flip, camera.scale, camera.near, camera.far,
                  camera.kind, camera.width, camera.height)


def linear_depth(camera: Camera, ndc_depth) -> jnp.ndarray:
    """NDC depth `z/w` (as in `Fragments.depth`) → distance along the view direction, world units."""
    z, n, f = jnp.asarray(ndc_depth), camera.near, camera.far
    if camera.kind == PERSPECTIVE:
        return 2 * f * n / ((f + n) - z * (f - n))
    return (z * (f - n) + (f + n)) / 2
