"""Batches of freeform and droplet fits sharded over two host CPU devices (one subprocess,
where `XLA_FLAGS=--xla_force_host_platform_device_count=2` can take effect): equal to the
unsharded runs, and each device holds its half of the batch."""

import json
import os
import subprocess
import sys
import textwrap

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = textwrap.dedent(
    """
    import json
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import inverse as inv
    from inverse.batch import held_rows, shard_batch, device_mesh

    assert len(jax.devices()) == 2, jax.devices()
    rng = np.random.default_rng(0)
    targets = [inv.logo_target(16), 0.5 + rng.uniform(size=(16, 16)), inv.logo_target(16, background=0.6)]
    opts = dict(iterations=20, sizes=(16,))
    sharded = inv.fit_heightfield_batch(targets, **opts)
    single = inv.fit_heightfield_batch(targets, devices=jax.devices()[:1], **opts)
    alone = [inv.fit_heightfield(t, **opts) for t in targets]
    diff_single = max(float(np.max(np.abs(a.height - b.height))) for a, b in zip(sharded.fits, single.fits))
    diff_alone = max(float(np.max(np.abs(a.height - b.height))) for a, b in zip(sharded.fits, alone))
    diff_hist = max(float(np.max(np.abs(a.history - b.history))) for a, b in zip(sharded.fits, alone))
    scale = max(float(np.max(np.abs(a.height))) for a in alone)
    x = shard_batch(np.zeros((4, 3)), device_mesh())

    # droplets: 16² (one stage), 3 targets padded to 4 (the padding row is skipped)
    def pool(theta):
        return np.asarray(inv.render_drops(np.asarray(theta), 16, 4, None, inv.Optics(), 16))
    drop_targets = [pool([[0.2, -0.1, 0.3, 0.03, 1.0]]), pool([[-0.3, 0.25, 0.25, -0.02, 2.0]]),
                    0.5 + rng.uniform(size=(16, 16))]
    dopts = dict(steps=4, starts=2, max_steps=5)
    dsharded = inv.fit_drops_batch(drop_targets, 1, **dopts)
    dalone = [inv.fit_drops(t, 1, **dopts) for t in drop_targets]
    drops = {"devices": dsharded.devices, "shards": dsharded.shards,
             "theta": max(float(np.max(np.abs(a.theta - b.theta))) for a, b in zip(dsharded.fits, dalone)),
             "loss": max(abs(a.loss - b.loss) / b.loss for a, b in zip(dsharded.fits, dalone)),
             "hist": max(float(np.max(np.abs(a.history - b.history))) for a, b in zip(dsharded.fits, dalone)),
             "same": [(a.result, a.iterations, a.history.shape) == (b.result, b.iterations, b.history.shape)
                      for a, b in zip(dsharded.fits, dalone)],
             "moved": [float(np.max(np.abs(a.history[-1] - a.history[0]))) for a in dsharded.fits]}
    print(json.dumps({"drops": drops, "devices": sharded.devices, "shards": sharded.shards,
                      "single_shards": single.shards, "diff_single": diff_single,
                      "diff_alone": diff_alone, "diff_hist": diff_hist, "scale": scale,
                      "held": held_rows(x), "count": len(sharded.fits),
                      "ssim": [f.ssim for f in sharded.fits]}))
    """
)


def test_sharded_batch_equals_unsharded_and_is_split():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu",
               PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env,
                       cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["count"] == 3 and len(out["devices"]) == 2
    # 3 targets padded to 4: two rows on each device, disjoint
    assert sorted(map(tuple, out["shards"])) == [(0, 1), (2, 3)]
    assert out["single_shards"] == [[0, 1, 2]]  # one device: no padding
    assert sorted(map(tuple, out["held"].values())) == [(0, 1), (2, 3)]
    # float64: the same arithmetic per problem, sharded or not, batched or alone; XLA fuses
    # a 1-, 2- or 3-row map differently, and 40 max-normalised Adam steps amplify the last-bit
    # differences to ~1e-11 (a row on the wrong device or target would differ by ~1e-1)
    assert out["diff_single"] <= 1e-9 * out["scale"], out
    assert out["diff_alone"] <= 1e-9 * out["scale"], out
    assert out["diff_hist"] <= 1e-9, out
    assert min(out["ssim"]) > 0.2
    # droplet fits: the same solves, sharded or one by one (float64; the same program per
    # problem, so equal to round-off), rows 0-1 on one device and 2-3 (3: padding) on the other
    drops = out["drops"]
    assert len(drops["devices"]) == 2
    assert sorted(map(tuple, drops["shards"])) == [(0, 1), (2, 3)]
    assert all(drops["same"]), drops
    assert drops["theta"] <= 1e-9 and drops["hist"] <= 1e-12 and drops["loss"] <= 1e-9, drops
    assert min(drops["moved"]) > 0  # every target's fit took steps
