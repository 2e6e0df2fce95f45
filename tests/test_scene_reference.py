"""The scene photon tracer: exact on flat water, and the fast caustic_map agrees with it."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxcaustics.metrics import box_downsample, caustic_error
from jaxcaustics.scene import caustic_map, caustic_map_reference, default_scene
from jaxcaustics.analytic import PoolModes

SURFACE = PoolModes([0.02, 0.015, 0.01], [(3, 2), (5, 4), (7, 3)])


def test_reference_flat_water_is_the_fast_map_on_interior_texels():
    r = 16
    scene = default_scene()
    fast = np.asarray(caustic_map(jnp.zeros((r, r)), scene, resolution=r))
    ref = np.asarray(caustic_map_reference(jnp.zeros((r, r)), scene, resolution=r, photons_per_pixel=16))
    # Texels away from any edge between receivers (or between above/under water): exact.
    code = np.argmax(fast > 0.1, axis=0) * 10 + np.round(fast.max(axis=0) * 50)
    pad = np.pad(code, 1, mode="edge")
    interior = np.all([pad[1 + a:1 + a + r, 1 + b:1 + b + r] == code for a in (-1, 0, 1) for b in (-1, 0, 1)], axis=0)
    assert interior.sum() > 100
    np.testing.assert_allclose(ref[:, interior], fast[:, interior], atol=1e-12)
    np.testing.assert_allclose(ref.sum(axis=0)[interior], fast.sum(axis=0)[interior], atol=1e-12)


def test_fast_map_agrees_with_the_reference_on_waves():
    n, r = 64, 32
    scene = default_scene()
    fast = np.asarray(caustic_map(SURFACE.sample(n), scene, resolution=r))
    refs = [np.asarray(caustic_map_reference(SURFACE, scene, resolution=r, photons_per_pixel=64, seed=s)) for s in (0, 1)]
    ref = 0.5 * (refs[0] + refs[1])
    floor, floor_ref = box_downsample(fast[0], 2), box_downsample(ref[0], 2)
    noise = float(caustic_error(box_downsample(refs[0][0], 2), box_downsample(refs[1][0], 2))) / 2
    err = float(caustic_error(floor, floor_ref))
    print(f"floor caustic error {err:.4f}, reference noise {noise:.4f}")
    assert err < 0.06 and noise < 0.03  # measured 0.041 and 0.015
    # Flux per receiver: floor, lit walls, ball.
    for k in (0, 2, 4, 5):
        np.testing.assert_allclose(fast[k].sum(), ref[k].sum(), rtol=0.02)
