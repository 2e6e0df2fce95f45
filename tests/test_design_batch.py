"""Batches of freeform and droplet fits sharded over devices, in subprocesses where the device
set-up can take effect: two host CPU devices in one process
(`XLA_FLAGS=--xla_force_host_platform_device_count=2`), equal to the fits one by one, each
device holding its half of the batch; and two processes (`jax.distributed` on this host, one
CPU device each, gloo collectives), the way several hosts run a batch: each process solves
only its own device's rows, every process receives every fit, equal to the one-process run.
The least-squares coarse stage (`coarse_solver="lm"`) goes through the batch path too (two devices)."""

import json
import os
import socket
import subprocess
import sys
import textwrap

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TIMEOUT = 1500  # seconds per subprocess: a hang guard (quiet ~60 s; 598 s was seen at load 15)

# The batches both set-ups fit (16², tiny: the cost is compiling), and what they report.
BATCHES = textwrap.dedent(
    """
    import numpy as np
    import inverse as inv

    rng = np.random.default_rng(0)
    targets = [inv.logo_target(16), 0.5 + rng.uniform(size=(16, 16)),
               inv.logo_target(16, background=0.6)]
    opts = dict(iterations=20, sizes=(16,))

    def pool(theta):
        return np.asarray(inv.render_drops(np.asarray(theta), 16, 4, None, inv.Optics(), 16))

    # droplets: 16² (one stage), 3 targets padded to 4 (the padding row is skipped)
    drop_targets = [pool([[0.2, -0.1, 0.3, 0.03, 1.0]]), pool([[-0.3, 0.25, 0.25, -0.02, 2.0]]),
                    0.5 + rng.uniform(size=(16, 16))]
    dopts = dict(steps=4, starts=2, max_steps=5, reseed=False)  # re-seeding: test_inverse_drops
    sharded = inv.fit_heightfield_batch(targets, **opts)
    dsharded = inv.fit_drops_batch(drop_targets, 1, **dopts)
    report = {"devices": sharded.devices, "shards": sharded.shards, "drop_shards": dsharded.shards,
              "height": [f.height.tolist() for f in sharded.fits],
              "theta": [f.theta.tolist() for f in dsharded.fits],
              "drop_results": [[f.result, f.iterations] for f in dsharded.fits]}
    """
)

TWO_DEVICES = "import jax\njax.config.update('jax_enable_x64', True)\n" + BATCHES + textwrap.dedent(
    """
    from inverse.batch import held_rows, shard_batch, device_mesh

    assert len(jax.devices()) == 2, jax.devices()
    # the least-squares coarse stage (its rows go through `per_device`, as the droplet fits'
    # do; the two-process run below covers that path with the droplets alone): stage 2 as
    # `opts`, on the same 3 targets, so its batched program is `sharded`'s
    lm_opts = dict(iterations=(3, 20), sizes=(8, 16), coarse_solver="lm")
    lm = inv.fit_heightfield_batch(targets, **lm_opts)
    single = inv.fit_heightfield_batch(targets, devices=jax.devices()[:1], **opts)
    alone = [inv.fit_heightfield(t, **opts) for t in targets]
    lm_alone = [inv.fit_heightfield(t, **lm_opts) for t in targets]
    dalone = [inv.fit_drops(t, 1, **dopts) for t in drop_targets]

    def most(pairs):
        return max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in pairs)

    x = shard_batch(np.zeros((4, 3)), device_mesh())
    drops = {"theta": most((a.theta, b.theta) for a, b in zip(dsharded.fits, dalone)),
             "loss": max(abs(a.loss - b.loss) / b.loss for a, b in zip(dsharded.fits, dalone)),
             "hist": most((a.history, b.history) for a, b in zip(dsharded.fits, dalone)),
             "same": [(a.result, a.iterations, a.history.shape) == (b.result, b.iterations, b.history.shape)
                      for a, b in zip(dsharded.fits, dalone)],
             "moved": [float(np.max(np.abs(a.history[-1] - a.history[0]))) for a in dsharded.fits]}
    report.update({
        "drops": drops, "single_shards": single.shards,
        "diff_single": most((a.height, b.height) for a, b in zip(sharded.fits, single.fits)),
        "diff_alone": most((a.height, b.height) for a, b in zip(sharded.fits, alone)),
        "diff_hist": most((a.history, b.history) for a, b in zip(sharded.fits, alone)),
        "diff_lm": most((a.height, b.height) for a, b in zip(lm.fits, lm_alone)),
        "lm_moved": min(float(np.max(np.abs(a.history[3] - a.history[0]))) for a in lm.fits),
        "scale": max(float(np.max(np.abs(a.height))) for a in alone),
        "held": held_rows(x), "count": len(sharded.fits), "ssim": [f.ssim for f in sharded.fits]})
    print(json.dumps(report))
    """
)

TWO_PROCESSES = textwrap.dedent(
    """
    import os
    import jax
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(os.environ["COORDINATOR"], num_processes=2,
                               process_id=int(os.environ["PROCESS"]))
    """
) + BATCHES + textwrap.dedent(
    """
    report.update(process=jax.process_index(), processes=jax.process_count())
    print(json.dumps(report))
    """
)


def _env(*xla_flags, **extra):
    """The subprocesses' environment: CPU JAX, this checkout first on the path, and the suite's
    `XLA_FLAGS` (conftest: LLVM optimisation level 0, compile-bound) with `xla_flags` appended."""
    flags = " ".join([os.environ.get("XLA_FLAGS", ""), *xla_flags]).strip()
    return dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=flags,
                PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""), **extra)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _last_json(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def two_devices():
    env = _env("--xla_force_host_platform_device_count=2")
    r = subprocess.run([sys.executable, "-c", "import json\n" + TWO_DEVICES], capture_output=True,
                       text=True, env=env, cwd=ROOT, timeout=TIMEOUT)
    assert r.returncode == 0, r.stderr[-3000:]
    return _last_json(r.stdout)


def _most(a, b) -> float:
    import numpy as np

    return max(float(np.max(np.abs(np.asarray(x) - np.asarray(y)))) for x, y in zip(a, b))


def test_sharded_batch_equals_unsharded_and_is_split(two_devices):
    out = two_devices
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
    # the least-squares coarse stage, sharded: equal to the fits one by one, and it moved
    assert out["diff_lm"] <= 1e-9 * out["scale"] and out["lm_moved"] > 0, out
    # droplet fits: the same solves, sharded or one by one (float64; the same program per
    # problem, so equal to round-off), rows 0-1 on one device and 2-3 (3: padding) on the other
    drops = out["drops"]
    assert sorted(map(tuple, out["drop_shards"])) == [(0, 1), (2, 3)]
    assert all(drops["same"]), drops
    assert drops["theta"] <= 1e-9 and drops["hist"] <= 1e-12 and drops["loss"] <= 1e-9, drops
    assert min(drops["moved"]) > 0  # every target's fit took steps


def test_batches_across_two_processes(two_devices):
    env = _env(COORDINATOR=f"127.0.0.1:{_free_port()}")  # one CPU device per process
    procs = [subprocess.Popen([sys.executable, "-c", "import json\n" + TWO_PROCESSES],
                              env=dict(env, PROCESS=str(k)), cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for k in range(2)]
    outs = []
    try:
        for p in procs:
            stdout, stderr = p.communicate(timeout=TIMEOUT)
            assert p.returncode == 0, stderr[-3000:]
            outs.append(_last_json(stdout))
    finally:
        for p in procs:
            p.kill()
    assert [o["process"] for o in outs] == [0, 1]
    ref = two_devices
    for o in outs:
        assert o["processes"] == 2 and len(o["devices"]) == 2
        # every process has every fit (padding dropped), equal to the one-process sharded run
        # (itself equal to the fits one by one); a row solved for the wrong target, or
        # missing from the gather, would differ by ~1e-1
        assert [len(o[k]) for k in ("height", "theta")] == [3, 3]
        assert _most(o["height"], ref["height"]) <= 1e-9 * ref["scale"]
        assert _most(o["theta"], ref["theta"]) <= 1e-9
        assert o["drop_results"] == ref["drop_results"]
    # 3 targets padded to 4: each process solved only the rows of its own device
    assert outs[0]["shards"] == [[0, 1], []] and outs[1]["shards"] == [[], [2, 3]]
    assert outs[0]["drop_shards"] == [[0, 1], []] and outs[1]["drop_shards"] == [[], [2, 3]]
