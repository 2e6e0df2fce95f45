"""`_shared_scatter.scatter_add_shared`: a flat scatter-add equal to JAX's under jit, vmap (the
trailing-batch rule for shared indices, JAX's rule for batched ones, nested maps) and both
modes of differentiation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxcaustics._shared_scatter import scatter_add_shared

P, SHAPE, T = 23, (4, 3, 5), 6  # a map of 23 pixels, 60 values, 6 batch members


def _plain(image, index, values):
    return image.at[index].add(values)


@pytest.fixture
def data():
    rng = np.random.default_rng(0)
    index = jnp.asarray(rng.integers(0, P, SHAPE), jnp.int32)  # repeated indices: they add
    return (jnp.asarray(rng.normal(size=(T, P))), index, jnp.asarray(rng.normal(size=(T,) + SHAPE)),
            jnp.asarray(rng.integers(0, P, (T,) + SHAPE), jnp.int32))


def test_equals_jax_scatter_add_under_jit(data):
    images, index, values, _ = data
    got = jax.jit(scatter_add_shared)(images[0], index, values[0])
    np.testing.assert_allclose(got, _plain(images[0], index, values[0]), rtol=1e-15, atol=1e-15)


@pytest.mark.parametrize("axes", [(0, None, 0), (None, None, 0), (0, None, None), (1, None, 2)])
def test_vmap_with_shared_indices_is_the_members_one_by_one(data, axes):
    images, index, values, _ = data
    args = [images, index, values]
    args[0] = images.T if axes[0] == 1 else (images if axes[0] == 0 else images[0])
    args[2] = jnp.moveaxis(values, 0, 2) if axes[2] == 2 else (values if axes[2] == 0 else values[0])
    got = jax.jit(jax.vmap(scatter_add_shared, in_axes=axes))(*args)
    want = np.stack([_plain(images[t] if axes[0] is not None else images[0], index,
                            values[t] if axes[2] is not None else values[0]) for t in range(T)])
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-14)


def test_vmap_with_batched_indices_and_nested_maps(data):
    images, index, values, indices = data
    got = jax.vmap(scatter_add_shared)(images, indices, values)
    want = np.stack([_plain(images[t], indices[t], values[t]) for t in range(T)])
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-14)
    # an outer map over pairs of members, the inner over members with the same indices
    nested = jax.vmap(jax.vmap(scatter_add_shared, in_axes=(0, None, 0)), in_axes=(0, 0, 0))
    got = nested(images.reshape(2, 3, P), indices[:2], values.reshape((2, 3) + SHAPE))
    want = np.stack([[_plain(images[3 * a + b], indices[a], values[3 * a + b]) for b in range(3)]
                     for a in range(2)])
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-14)


def test_gradients_in_both_modes_and_jacfwd(data):
    images, index, values, _ = data

    def f(image, values):
        return jnp.sin(scatter_add_shared(image, index, values))

    check_grads(f, (images[0], values[0]), order=2, modes=("fwd", "rev"), eps=1e-6, atol=1e-7,
                rtol=1e-7)
    jac = jax.jit(jax.jacfwd(lambda v: scatter_add_shared(images[0], index, v)))(values[0])
    want = jax.jacfwd(lambda v: _plain(images[0], index, v))(values[0])
    np.testing.assert_array_equal(jac, want)
