"""Batches of freeform fits sharded over devices: a `Mesh` over `jax.devices()`, the batch axis
split with `NamedSharding(mesh, P("batch"))`, each device running its own shard
(`jax.shard_map` of the same chunk of descent steps `fit_heightfield` runs).

The same code runs on several host CPU devices
(`XLA_FLAGS=--xla_force_host_platform_device_count=K`), on GPUs, or across hosts after
`jax.distributed.initialize()` (`jax.devices()` then lists every host's devices).
"""

from __future__ import annotations

import dataclasses
import time

import equinox as eqx
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from jaxcaustics._checks import check_callable, check_bool

from . import _design as core
from .freeform import HeightfieldFit, make_plan, read_target, result, run

AXIS = "batch"


def device_mesh(devices=None) -> Mesh:
    """A 1-D `Mesh` named `"batch"` over `devices` (default `jax.devices()`)."""
    devices = jax.devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("devices must name at least one device")
    return Mesh(np.asarray(devices, dtype=object), (AXIS,))


def shard_batch(x, mesh: Mesh):
    """Put an array with a leading batch axis (a multiple of the mesh size) on the mesh,
    split along that axis (`NamedSharding(mesh, P("batch"))`)."""
    return jax.device_put(x, NamedSharding(mesh, P(AXIS)))


@eqx.filter_jit
def _sharded_chunk(states, targets, optics, hyper, cfg, mesh):
    f = jax.shard_map(
        lambda s, t, o, h: core.chunk(s, t, o, h, cfg),
        mesh=mesh,
        in_specs=(P(AXIS), P(AXIS), P(), P()),
        out_specs=(P(AXIS), P(AXIS)),
        # the renderer's `lax.cond`s (materialised footprints) mix per-device and replicated
        # values; every device runs its own problems, so no cross-device checking is needed
        check_vma=False,
    )
    return f(states, targets, optics, hyper)


@dataclasses.dataclass(frozen=True)
class HeightfieldBatch:
    """The result of `fit_heightfield_batch`.

    - `fits`: one `HeightfieldFit` per target, in order.
    - `devices`: the mesh's devices (names); `shards`: for each device, the batch rows of
      the fitted parameters it holds (read from the sharded result; padding rows, repeats
      of the last target, included).
    - `wall_time`: seconds for the whole batch.
    """

    fits: list
    devices: tuple
    shards: tuple
    wall_time: float


def fit_heightfield_batch(targets, *, resolution: int | None = None, devices=None,
                          progress=None, verbose: bool = False, **options) -> HeightfieldBatch:
    """`fit_heightfield` on a batch of targets, the batch sharded across devices.

    **Arguments:**

    - `targets`: a sequence of images (each `(H, H)`/`(H, H, C)` or a path) or a `(B, H, H)`
      array; each is prepared like `fit_heightfield`'s target, at `resolution` (default the
      first target's size).
    - `devices`: the devices to shard over (default `jax.devices()`). The batch is padded to
      a multiple of their number (repeats of the last target, dropped from the result).
    - `**options`: `fit_heightfield`'s fit options (`method`, `iterations`, `init`, ...);
      the same for every target.

    **Returns:** a `HeightfieldBatch`; its fits equal `fit_heightfield`'s one by one.
    """
    started = time.perf_counter()
    check_callable("progress", progress)
    verbose = check_bool("verbose", verbose)
    if isinstance(targets, (str, bytes)) or not hasattr(targets, "__len__") or len(targets) == 0:
        raise ValueError("targets must be a non-empty sequence of images or a (B, H, H) array")
    prepared = []
    for k, t in enumerate(targets):
        try:
            prepared.append(read_target(t, resolution))
        except (ValueError, TypeError) as e:
            raise type(e)(f"targets[{k}]: {e}") from None
        resolution = prepared[0].shape[0]
    for k, t in enumerate(prepared):
        if t.shape != prepared[0].shape:  # pragma: no cover - read_target resamples all to R
            raise ValueError(f"targets[{k}] has shape {t.shape}, expected {prepared[0].shape}")
    plan = make_plan(resolution, **options)
    mesh = device_mesh(devices)
    count = len(prepared)
    padded = -(-count // mesh.size) * mesh.size
    stack = np.stack(prepared + [prepared[-1]] * (padded - count))

    def runner(states, tk, optics, hyper, cfg):
        return _sharded_chunk(states, tk, optics, hyper, cfg, mesh)

    out = run(plan, stack, runner=runner, place=lambda x: shard_batch(x, mesh),
              progress=progress, verbose=verbose)
    held = held_rows(out["parameters"])
    shards = tuple(held.get(str(d), ()) for d in mesh.devices.flat)
    fits = [result(plan, out, k, prepared[k], started) for k in range(count)]
    return HeightfieldBatch(fits=fits, devices=tuple(str(d) for d in mesh.devices.flat),
                            shards=shards, wall_time=time.perf_counter() - started)


def held_rows(x) -> dict:
    """For a sharded array with a leading batch axis: device name → the rows it holds."""
    out = {}
    for s in x.addressable_shards:
        idx = s.index[0]
        start = 0 if idx.start is None else idx.start
        stop = x.shape[0] if idx.stop is None else idx.stop
        out[str(s.device)] = tuple(range(start, stop))
    return out


__all__ = ["HeightfieldBatch", "HeightfieldFit", "device_mesh", "fit_heightfield_batch",
           "held_rows", "shard_batch"]
