"""Batches of fits sharded over devices: a `Mesh` over `jax.devices()`, the batch axis split
with `NamedSharding(mesh, P("batch"))`; each device runs its own rows — of the same chunk of
descent steps `fit_heightfield` runs (`jax.shard_map`, `fit_heightfield_batch`), or of the
same least-squares stage solves `fit_drops` (and `fit_heightfield(coarse_solver="lm")`) run,
one problem after another (`per_device`, `fit_drops_batch`).

The same code runs on several host CPU devices
(`XLA_FLAGS=--xla_force_host_platform_device_count=K`), on GPUs, or across processes and
hosts after `jax.distributed.initialize()` (`jax.devices()` then lists every process's
devices; each process runs its own devices' rows and every process receives every result,
`to_host`; on CPUs, collectives need `jax.config.update("jax_cpu_collectives_implementation",
"gloo")` before the initialisation). Every process must call the batch function with the same
targets and options.
"""

from __future__ import annotations

import dataclasses
import inspect
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from jaxcaustics._checks import check_callable, check_bool

from . import _design as core
from ._stages import stage_solve
from .drops import DropFit, _setup, _starts, descend, finish, fit_drops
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

    def lm_runner(us, tk, optics, hyper, cfg, solver):
        return per_device(_lm_rows, (us, tk), (optics, hyper), cfg, solver)

    out = run(plan, stack, runner=runner, lm_runner=lm_runner,
              place=lambda x: shard_batch(x, mesh), fetch=to_host, progress=progress,
              verbose=verbose)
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


@eqx.filter_jit
def _local_stage(rows, shared, solver, config):
    """One device's stage solves: `rows = (z, mask, target, level, floor, active)` with a
    leading axis, solved one after another (`lax.map` of `fit_drops`' `stage_solve`);
    inactive rows are skipped (`lax.cond`: zeros)."""
    blur_m, water, optics, bounds = shared

    def one(row):
        z, mask, target, level, floor, active = row

        def go():
            return stage_solve(z, mask, target, blur_m, water, optics, bounds, level, floor,
                               solver, config)

        shapes = jax.eval_shape(go)
        return jax.lax.cond(active, go,
                            lambda: jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes))

    return jax.lax.map(one, rows)


def per_device(fn, sharded, shared, *static):
    """`fn(local, shared, *static)` on every device this process holds, each with its own
    rows of `sharded` (a pytree of arrays split along the batch axis by `shard_batch`) and
    its copy of `shared` (a pytree of arrays); every device's work is dispatched before any
    result is awaited, so the devices work at once. **Returns:** `fn`'s outputs as global
    arrays split like `sharded` (each device's rows on that device).

    (Not `shard_map`: lineax's linear solves inside it compare operator structures that carry
    the manual mesh with vector structures that do not, and refuse — patrick-kidger/lineax
    issue 185. A `vmap` over the devices' rows under `jit` partitions correctly but ran 3×
    slower than a loop over the targets.)"""
    lead = jax.tree.leaves(sharded)[0]
    count = len(lead.addressable_shards)
    outs = []
    for k in range(count):
        local = jax.tree.map(lambda x: x.addressable_shards[k].data, sharded)
        device = lead.addressable_shards[k].device
        outs.append(fn(local, jax.device_put(shared, device), *static))
    treedef = jax.tree.structure(outs[0])
    leaves = [jax.tree.leaves(o) for o in outs]
    glob = []
    for j in range(len(leaves[0])):
        parts = [lv[j] for lv in leaves]
        shape = (lead.shape[0],) + parts[0].shape[1:]
        glob.append(jax.make_array_from_single_device_arrays(shape, lead.sharding, parts))
    return jax.tree.unflatten(treedef, glob)


def to_host(x) -> np.ndarray:
    """A (possibly sharded) array as one numpy array on this host: across hosts (after
    `jax.distributed.initialize()`) every process receives every row."""
    if getattr(x, "is_fully_addressable", True):
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


def _lm_rows(rows, shared, cfg, solver):
    us, targets = rows
    optics, hyper = shared
    return core.lm_stage_jit(us, targets, optics, hyper, cfg, solver)


@dataclasses.dataclass(frozen=True)
class DropBatch:
    """The result of `fit_drops_batch`: `fits` (one `DropFit` per target, in order),
    `devices`, `shards` (per device, the batch rows of the last stage's solutions it held;
    padding rows included), `wall_time` (seconds)."""

    fits: list
    devices: tuple
    shards: tuple
    wall_time: float


def fit_drops_batch(targets, n_drops, *, steps: int, devices=None, **options) -> DropBatch:
    """`fit_drops` on a batch of targets, the batch sharded across devices.

    Every stage solves one start of every target at once: the rows (starts, stage targets,
    saturation levels, tolerances) sharded along the batch axis, each device solving its
    rows one after another through `fit_drops`' own stage solve; a target whose start was
    accepted skips its remaining starts (its rows go inactive), as in `fit_drops`.

    **Arguments:**

    - `targets`: a sequence of images (arrays or paths, each as `fit_drops`' `target`), all
      prepared to the same resolution (`resolution`, default the first target's size).
    - `n_drops`: drops per target, an integer >= 0 (`"auto"` is not batched: counts differ).
    - `steps`, `**options`: `fit_drops`' options, the same for every target (`callback`
      is called per target and stage).
    - `devices`: the devices to shard over (default `jax.devices()`); the batch is padded to
      a multiple of their number (inactive rows).

    **Returns:** a `DropBatch`; its fits equal `fit_drops`' one by one (to round-off).
    """
    started = time.perf_counter()
    if isinstance(n_drops, str):
        raise ValueError(f"n_drops must be an integer >= 0 for a batch (not 'auto'), got {n_drops!r}")
    if isinstance(targets, (str, bytes)) or not hasattr(targets, "__len__") or len(targets) == 0:
        raise ValueError("targets must be a non-empty sequence of images or a (B, H, H) array")
    defaults = {k: v.default for k, v in inspect.signature(fit_drops).parameters.items()
                if v.kind is inspect.Parameter.KEYWORD_ONLY and k != "steps"}
    unknown = sorted(set(options) - set(defaults))
    if unknown:
        raise TypeError(f"fit_drops_batch got unknown options {unknown}")
    opts = defaults | options
    problems = []
    for k, t in enumerate(targets):
        try:
            problems.append(_setup(t, n_drops, steps=steps, **opts))
        except (ValueError, TypeError) as e:
            raise type(e)(f"targets[{k}]: {e}") from None
        opts["resolution"] = problems[0].target.shape[0]
    mesh = device_mesh(devices)
    count = len(problems)
    if problems[0].n_drops == 0:
        fits = [fit_drops(p.target, 0, steps=steps) for p in problems]
        return DropBatch(fits, tuple(str(d) for d in mesh.devices.flat), (),
                         time.perf_counter() - started)
    zs = [_starts(p) for p in problems]
    padded = -(-count // mesh.size) * mesh.size
    first = problems[0]
    held = {}

    def solve(k, items):
        stage = first.run.stages[k]
        z0 = np.zeros((padded,) + np.shape(items[0][1]))
        active = np.zeros(padded, bool)
        for b, z in items:
            z0[b], active[b] = z, True
        pad = list(range(count)) + [count - 1] * (padded - count)
        dtype = first.dtype
        rows = (z0, np.ones((padded, first.n_drops)),
                np.stack([problems[b].run.stages[k]["target_np"] for b in pad]),
                np.stack([float(problems[b].run.level) for b in pad]),
                np.stack([float(problems[b].run.stages[k]["floor"]) for b in pad]))
        rows = tuple(shard_batch(np.asarray(x, dtype), mesh) for x in rows)
        rows += (shard_batch(active, mesh),)
        shared = (stage["blur"], stage["water"], first.optics, first.bounds)
        out = jax.block_until_ready(per_device(_local_stage, rows, shared, stage["solver"],
                                               stage["config"]))
        held.clear()
        held.update(held_rows(out[0]))
        z, st, ks, hist, loss, img = (to_host(x) for x in out)
        return [{"z": z[b], "status": int(st[b]), "steps": int(ks[b]), "history": hist[b],
                 "loss": float(loss[b]), "image": img[b]} for b, _ in items]

    outs = descend(problems, zs, 0, solve)
    fits = [finish(p, o, started) for p, o in zip(problems, outs)]
    return DropBatch(fits=fits, devices=tuple(str(d) for d in mesh.devices.flat),
                     shards=tuple(held.get(str(d), ()) for d in mesh.devices.flat),
                     wall_time=time.perf_counter() - started)


__all__ = ["DropBatch", "DropFit", "HeightfieldBatch", "HeightfieldFit", "device_mesh",
           "fit_drops_batch", "fit_heightfield_batch", "held_rows", "per_device", "shard_batch",
           "to_host"]
