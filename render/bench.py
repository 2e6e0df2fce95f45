"""Rasteriser benchmark: the 256² water mesh, a box pool and an icosphere ball at 512×512.

`python -m render.bench [--size 512] [--water 256] [--repeats 15] [--method spans bbox] [--view above|low]`
prints, per method: the work (rows and pixel candidates; the budgets are set to them plus a
margin), compile times apart, and the median (and min) wall time after warm-up of `rasterize`
and of `interpolate` for three attributes (position, normal, uv: 8 channels), float32, with the
median process CPU time beside it (steadier than wall time when the machine is shared).
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from .camera import look_at, project
from .mesh import box_pool, grid_mesh, icosphere
from .raster import interpolate, rasterize, work_needed


def default_scene(water: int = 256):
    """`(vertices (V, 3), faces (F, 3), normals (V, 3), uv (V, 2))`: waves + pool + ball, float32."""
    i, j = np.meshgrid(np.arange(water), np.arange(water), indexing="ij")
    height = 0.03 * np.sin(0.21 * i + 0.1) * np.cos(0.17 * j) + 0.02 * np.sin(0.05 * (i + 2 * j))
    wv, wf = grid_mesh(jnp.asarray(height, jnp.float32))
    pv, pf = box_pool()
    bv, bf = icosphere(3, center=(0.3, -0.55, -0.2), radius=0.25)
    parts = [(np.asarray(wv), wf), (pv, pf), (bv, bf)]
    verts, faces, offset = [], [], 0
    for v, f in parts:
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
    verts = np.concatenate(verts).astype(np.float32)
    faces = np.concatenate(faces).astype(np.int32)
    normals = verts / np.maximum(np.linalg.norm(verts, axis=-1, keepdims=True), 1e-6)
    uv = verts[:, [0, 2]] * 0.5 + 0.5
    return verts, faces, normals.astype(np.float32), uv.astype(np.float32)


def _time(fn, repeats):
    """Median and min wall time, and median process CPU time (steadier on a shared machine), s."""
    times, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(times), min(times), statistics.median(cpu)


def _round_up(n: int, quantum: int = 16384) -> int:
    return max(quantum, -(-n // quantum) * quantum)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--water", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--method", nargs="+", default=["spans", "bbox"])
    ap.add_argument("--view", choices=("above", "low"), default="above",
                    help="above: the pool from outside; low: eye inside the pool just over the water "
                         "(part of the mesh is behind the camera: near-plane clipping runs)")
    args = ap.parse_args(argv)
    verts, faces, normals, uv = default_scene(args.water)
    eye, target = ((0.0, 1.7, 2.4), (0.0, -0.45, 0.0)) if args.view == "above" else ((0.1, 0.12, 0.6), (0.2, -0.3, -1.0))
    cam = look_at(eye, target, fov_y_deg=45.0 if args.view == "above" else 70.0, width=args.size,
                  height=args.size, near=0.05, far=20.0)
    cam = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), cam)
    verts_j, faces_j = jnp.asarray(verts), jnp.asarray(faces)
    attrs = jnp.asarray(np.concatenate([verts, normals, uv], axis=1))
    print(f"scene: {len(faces)} triangles ({2 * (args.water - 1) ** 2} water, 10 pool, 1280 ball), "
          f"{len(verts)} vertices, image {args.size}x{args.size}, view {args.view}, {jax.devices()[0].platform}, "
          f"{jax.config.jax_enable_x64 and 'x64' or 'float32'}")
    for method in args.method:
        rows, frags = work_needed(project(cam, verts_j), faces_j, width=cam.width, height=cam.height, method=method)
        max_rows, max_fragments = _round_up(int(rows * 1.1)), _round_up(int(frags * 1.1))
        run = lambda: rasterize(cam, verts_j, faces_j, method=method, max_rows=max_rows, max_fragments=max_fragments)
        t0 = time.perf_counter()
        frag = jax.block_until_ready(run())
        compile_raster = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(interpolate(attrs, faces_j, frag))
        compile_interp = time.perf_counter() - t0
        med, best, cpu = _time(run, args.repeats)
        imed, ibest, icpu = _time(lambda: interpolate(attrs, faces_j, frag), args.repeats)
        print(f"method={method:5s} rows={rows} candidates={frags} (budgets {max_rows}, {max_fragments}) "
              f"covered={int(frag.covered.sum())} overflow={int(frag.overflow)}")
        print(f"  rasterize   median {med * 1e3:7.1f} ms  min {best * 1e3:7.1f} ms  cpu {cpu * 1e3:7.1f} ms  "
              f"(first call incl. compile {compile_raster:.1f} s)")
        print(f"  interpolate median {imed * 1e3:7.1f} ms  min {ibest * 1e3:7.1f} ms  cpu {icpu * 1e3:7.1f} ms  "
              f"(8 channels; first call {compile_interp:.1f} s)")


if __name__ == "__main__":
    main()
