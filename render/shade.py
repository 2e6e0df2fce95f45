"""Per-pixel shading: Phong, Fresnel at the water surface, the water's tint, the sky.

Everything here is elementwise over images: vectors are `(…, 3)` arrays (images `(H, W, 3)`),
colours are linear RGB, directions point the way light (or the view ray) travels unless a
name says otherwise (`to_light`, `to_eye` point away from the shaded point). All functions
are smooth where the physics is, so shading is differentiable with respect to normals (hence
heights), the light direction and the materials.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxcaustics.optics import fresnel_transmittance, refract_components

WATER_ABSORPTION = (0.45, 0.09, 0.06)
"""Beer–Lambert absorption of pool water per world unit (r, g, b): red fades first."""

WATER_COLOR = (0.02, 0.12, 0.16)
"""The colour that scattering inside deep water tends to (linear RGB)."""


def dot(a, b):
    """`a · b` over the last axis (of length 3), keeping it: `(…, 1)`.

    Written out per component: on XLA CPU a reduction over a minor axis of 3 is ~3× slower."""
    a, b = jnp.broadcast_arrays(a, b)
    return a[..., 0:1] * b[..., 0:1] + a[..., 1:2] * b[..., 1:2] + a[..., 2:3] * b[..., 2:3]


def norm(v):
    """`|v|` over the last axis (of length 3), keeping it: `(…, 1)`."""
    return jnp.sqrt(dot(v, v))


def normalize(v):
    """`v / |v|` over the last axis (zero vectors stay zero)."""
    n = norm(v)
    return v / jnp.where(n > 0, n, 1.0)


def reflect(d, n):
    """Mirror direction `d` about unit normal `n`: `d − 2 (d·n) n`."""
    return d - 2.0 * dot(d, n) * n


def refract(d, n, ior):
    """Refract unit directions `d` (…, 3) at unit normals `n` facing against `d`.

    `ior` is the relative index behind/in front (1.333 entering water, 1/1.333 leaving it).

    **Returns:** `(t, transmittance)`: `t` (…, 3) and the unpolarised Fresnel power
    transmittance (…, 1), exactly 0 under total internal reflection (`jaxcaustics.optics`).
    """
    t, cos_i, cos_t = refract_components(tuple(d[..., k] for k in range(3)),
                                         tuple(n[..., k] for k in range(3)), ior)
    trans = fresnel_transmittance(jnp.abs(cos_i), cos_t, ior)
    return jnp.stack(t, axis=-1), jnp.clip(trans, 0.0, 1.0)[..., None]


def phong(albedo, normal, to_light, to_eye, *, light=1.0, specular=0.0, shininess=32.0, ambient=0.0):
    """Phong reflection: `albedo·(ambient + light·max(0, n·l)) + light·specular·max(0, r·v)^s`.

    **Arguments:** `albedo` (…, 3) linear RGB; `normal`, `to_light`, `to_eye` (…, 3) unit
    vectors; `light` the light's irradiance (scalar, (…, 1) for shadows/caustics, or (…, 3));
    `specular` (scalar or (…, 1)), `shininess` (Phong exponent), `ambient` (scalar or (…, 3)).

    **Returns:** (…, 3) outgoing radiance, linear RGB.
    """
    n_l = dot(normal, to_light)
    lit = n_l > 0
    diffuse = jnp.maximum(n_l, 0.0)
    r = reflect(-to_light, normal)
    r_v = jnp.maximum(dot(r, to_eye), 0.0)
    # `r_v ** s` has an infinite derivative at 0 for s < 1: keep it where it matters.
    highlight = jnp.where(lit & (r_v > 0), jnp.where(r_v > 0, r_v, 1.0) ** shininess, 0.0)
    return albedo * (ambient + light * diffuse) + light * specular * highlight


def water_tint(color, distance, *, absorption=WATER_ABSORPTION, water_color=WATER_COLOR):
    """Light that travelled `distance` (…, 1) world units through water: absorbed by
    Beer–Lambert, and replaced by the water's own scattered colour.

    `color · e^(−a·d) + water_color · (1 − e^(−a·d))`, per channel; `distance = 0` is the
    identity. **Returns:** (…, 3).
    """
    keep = jnp.exp(-jnp.asarray(absorption) * distance)
    return color * keep + jnp.asarray(water_color) * (1.0 - keep)


def sky(direction, sun_dir, *, zenith=(0.25, 0.45, 0.85), horizon=(0.75, 0.85, 0.95),
        ground=(0.30, 0.28, 0.25), sun=(30.0, 27.0, 22.0), sun_size=0.9995):
    """A procedural sky: horizon-to-zenith gradient, a dim ground below, and the sun's disc.

    **Arguments:** `direction` (…, 3) unit view directions (pointing away from the eye, into the
    sky); `sun_dir` (3,) the way sunlight travels (pointing down); `sun_size` the cosine of the
    sun disc's angular radius.

    **Returns:** (…, 3) linear RGB radiance.
    """
    up = direction[..., 1:2]
    t = jnp.clip(up, 0.0, 1.0) ** 0.5
    base = jnp.where(up >= 0, jnp.asarray(horizon) * (1 - t) + jnp.asarray(zenith) * t, jnp.asarray(ground))
    to_sun = -normalize(jnp.asarray(sun_dir))
    c = dot(direction, to_sun)
    disc = jnp.clip((c - sun_size) / (1.0 - sun_size), 0.0, 1.0)
    return base + jnp.asarray(sun) * disc * (up >= 0)


def bilinear_taps(width: int, height: int, px, py):
    """Where a bilinear sample of a `(height, width)` image at continuous pixel coordinates
    `(px, py)` (…,) reads: pixel `[i, j]`'s centre is `(j + 0.5, i + 0.5)`; edges are clamped.

    **Returns:** `(index, fx, fy, step_x, step_y)`: `(…)` int32 flat index `i·width + j` of the
    top-left texel, the fractions `(…)` towards the next column and row, and the static flat
    offsets of that column and row (0 on a one-texel axis). See `sample_taps`.
    """
    x = jnp.clip(px - 0.5, 0.0, width - 1.0)
    y = jnp.clip(py - 0.5, 0.0, height - 1.0)
    x0 = jnp.clip(jnp.floor(x), 0, max(width - 2, 0)).astype(jnp.int32)
    y0 = jnp.clip(jnp.floor(y), 0, max(height - 2, 0)).astype(jnp.int32)
    return y0 * width + x0, x - x0, y - y0, int(width > 1), width * int(height > 1)


def sample_taps(texels, taps):
    """Bilinear samples of `texels` `(H·W, C)` (an image's rows, flattened) at `bilinear_taps`.

    Four row gathers (on XLA CPU a gather of a few contiguous floats costs about one scalar
    gather). **Returns:** (…, C).
    """
    k, fx, fy, sx, sy = taps
    fx, fy = fx[..., None], fy[..., None]
    top = texels[k] * (1 - fx) + texels[k + sx] * fx
    bottom = texels[k + sy] * (1 - fx) + texels[k + sy + sx] * fx
    return top * (1 - fy) + bottom * fy


def sample_bilinear(image, px, py):
    """Sample an `(H, W, C)` image at continuous pixel coordinates (…,) with bilinear
    weights; pixel `[i, j]`'s centre is `(px, py) = (j + 0.5, i + 0.5)`; edges are clamped.

    **Returns:** (…, C). Differentiable in the image and (piecewise) in the coordinates.
    """
    h, w = image.shape[0], image.shape[1]
    return sample_taps(image.reshape(h * w, -1), bilinear_taps(w, h, px, py))
