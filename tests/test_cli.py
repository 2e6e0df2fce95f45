"""The `jaxcaustics` command: help, a tiny simulate run, frames, and early failure."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxcaustics
import jaxcaustics as jc
from jaxcaustics import cli
from jaxcaustics.drops import default_drops

SCRIPT = Path(sys.executable).with_name("jaxcaustics")  # the installed console script
F32 = dict(rtol=1e-5, atol=1e-7)  # float32 rounding (fused vs single-step paths)
NEEDS_PROC = pytest.mark.skipif(not Path("/proc/self").exists(),
                                reason="needs Linux /proc (a folder that takes no new files, even from root)")


def _run(*args):
    assert SCRIPT.is_file(), f"console script not installed at {SCRIPT}"
    return subprocess.run([str(SCRIPT), *args], capture_output=True, text=True, timeout=120)


def test_help():
    r = _run("--help")
    assert r.returncode == 0, r.stderr
    for word in ("simulate", "bench", "fit"):
        assert word in r.stdout


def test_simulate_help():
    r = _run("simulate", "--help")
    assert r.returncode == 0, r.stderr
    for opt in ("--size", "--steps", "--out", "--save-every", "--boundary", "--quiet"):
        assert opt in r.stdout


def test_no_subcommand_is_an_error():
    r = _run()
    assert r.returncode != 0
    assert "command" in r.stderr


def _reference(size, steps, run_steps=None):
    """The default pool after `steps` updates of a `run_steps`-update run (default `steps`):
    the default drops' fall steps depend on the run's length."""
    params = jc.WaterParams()
    drops = default_drops(3, None, steps if run_steps is None else run_steps)
    return jc.simulate(jc.rest_state(size), params, steps, drops=drops)


def test_simulate_writes_exr_heights(tmp_path, capsys):
    out = tmp_path / "h.exr"
    assert cli.main(["simulate", "--size", "16", "--steps", "5", "--out", str(out), "--quiet"]) == 0
    h = jc.read_image(out)
    assert h.shape == (16, 16)
    np.testing.assert_allclose(h, np.asarray(_reference(16, 5).height), **F32)
    assert np.abs(h).max() > 1e-3  # the first default drop falls at step 0
    assert "wrote" in capsys.readouterr().out
    assert [p.name for p in tmp_path.iterdir()] == ["h.exr"]


def test_simulate_writes_png(tmp_path):
    out = tmp_path / "h.png"
    assert cli.main(["simulate", "--size", "16", "--steps", "5", "--out", str(out), "--quiet"]) == 0
    img = jc.read_image(out)
    assert img.shape == (16, 16)
    h = np.asarray(_reference(16, 5).height)
    expect = 0.5 + 0.5 * h / np.abs(h).max()  # [-max|h|, max|h|] → [0, 1]
    assert np.abs(img - expect).max() <= 0.5 / 255 + 1e-5


def test_simulate_save_every_writes_frames(tmp_path):
    out = tmp_path / "h.exr"
    args = ["simulate", "--size", "16", "--steps", "5", "--save-every", "2", "--out", str(out), "--quiet"]
    assert cli.main(args) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["h.exr", "h_0001.exr", "h_0002.exr"]
    for i, steps in ((1, 2), (2, 4)):
        frame = jc.read_image(tmp_path / f"h_{i:04d}.exr")
        np.testing.assert_allclose(frame, np.asarray(_reference(16, steps, run_steps=5).height), **F32)
    np.testing.assert_allclose(jc.read_image(out), np.asarray(_reference(16, 5).height), **F32)


def test_simulate_periodic_and_params(tmp_path):
    out = tmp_path / "h.exr"
    args = ["simulate", "--size", "16", "--steps", "4", "--boundary", "periodic", "--coupling", "0.3",
            "--attenuation", "0.9", "--out", str(out), "--quiet"]
    assert cli.main(args) == 0
    ref = jc.simulate(jc.rest_state(16), jc.WaterParams(0.3, 0.9, "periodic"), 4, drops=default_drops(3, None, 4))
    np.testing.assert_allclose(jc.read_image(out), np.asarray(ref.height), **F32)


def test_unwritable_output_fails_before_work(tmp_path, monkeypatch, capsys):
    def no_work(*a, **k):
        raise AssertionError("simulate ran before the output path was checked")

    monkeypatch.setattr(jaxcaustics, "simulate", no_work)
    out = tmp_path / "missing" / "h.png"
    code = cli.main(["simulate", "--size", "16", "--steps", "5", "--out", str(out), "--quiet"])
    assert code == 2
    err = capsys.readouterr().err
    assert "error" in err and str(tmp_path / "missing") in err
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    "extra,match",
    [
        (["--size", "1"], "argument --size: must be >= 2, got 1"),
        (["--size", "2.5"], "argument --size: must be an integer, got '2.5'"),
        (["--steps", "-1"], "argument --steps: must be >= 0, got -1"),
        (["--save-every", "0"], "argument --save-every: must be >= 1, got 0"),
        (["--drops", "-1"], "argument --drops: must be >= 0, got -1"),
        (["--seed", "-3"], "argument --seed: must be >= 0, got -3"),
        (["--resolution", "-5"], "argument --resolution: must be >= 1, got -5"),
        (["--resolution", "0"], "argument --resolution: must be >= 1, got 0"),
        (["--depth", "0"], "argument --depth: must be > 0, got 0"),
        (["--depth", "nan"], "argument --depth: must be finite"),
        (["--save-every", "2", "--depth", "-1"], "argument --depth: must be > 0, got -1"),
        (["--caustics", "c.png", "--depth", "0"], "argument --depth: must be > 0"),
        (["--attenuation", "1.5"], "argument --attenuation: must be <= 1"),
        (["--coupling", "0"], "argument --coupling: must be > 0"),
        (["--coupling", "inf"], "argument --coupling: must be finite"),
        (["--coupling", "0.6", "--attenuation", "1.0"], "stability bound"),
        (["--boundary", "wrap"], "argument --boundary: invalid choice"),
    ],
)
def test_bad_arguments_exit_2_before_writing(tmp_path, monkeypatch, capsys, extra, match):
    def no_work(*a, **k):
        raise AssertionError("simulate ran before the arguments were checked")

    monkeypatch.setattr(jaxcaustics, "simulate", no_work)
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "h.png"
    code = cli.main(["simulate", "--size", "16", "--steps", "5", "--out", str(out), "--quiet", *extra])
    assert code == 2
    err = capsys.readouterr().err
    assert match in err
    _assert_one_line(err, "simulate")
    assert list(tmp_path.iterdir()) == []


def _assert_one_line(err: str, command: str) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"jaxcaustics {command}: error: "), err
    assert "Traceback" not in err


@pytest.mark.parametrize(
    "extra,match",
    [
        (["--out", "x.png", "--caustics", "x.png"], "--caustics 'x.png' is the same file as --out 'x.png'"),
        (["--out", "x.png", "--caustics", "./sub/../x.png"], "is the same file as --out"),
        (["--out", "a.png", "--caustics", "a_0001.png", "--save-every", "2"],
         "--out frame 1 'a_0001.png' is the same file as --caustics"),
        (["--out", "a_0002.png", "--caustics", "a.png", "--save-every", "2"],
         "--caustics frame 2 'a_0002.png' is the same file as --out"),
    ],
)
def test_colliding_outputs_refused(tmp_path, monkeypatch, capsys, extra, match):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sub").mkdir()
    code = cli.main(["simulate", "--size", "8", "--steps", "4", "--quiet", *extra])
    assert code == 2
    err = capsys.readouterr().err
    assert match in err
    _assert_one_line(err, "simulate")
    assert [p.name for p in tmp_path.iterdir()] == ["sub"]


def test_fit_output_equal_to_input_refused(tmp_path, capsys):
    target = tmp_path / "t.exr"
    jc.write_image(target, np.ones((8, 8), np.float32))
    before = target.read_bytes()
    assert cli.main(["fit", str(target), "--freeform", "--size", "8", "--out", str(target)]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "would overwrite the input target" in err
    _assert_one_line(err, "fit")
    out = tmp_path / "h.png"
    assert cli.main(["fit", str(target), "--freeform", "--size", "8", "--out", str(out),
                     "--plot", str(tmp_path / "." / "h.png")]) == 2
    err = capsys.readouterr().err
    assert "--plot" in err and "is the same file as --out" in err
    assert cli.main(["fit", str(target), "--size", "8", "--out", str(tmp_path / "f.json"),
                     "--plot", str(target)]) == 2
    assert "--plot" in capsys.readouterr().err
    assert target.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["t.exr"]


@pytest.mark.parametrize(
    "extra,match",
    [
        (["--drops", "0"], "argument --drops: must be >= 1"),
        (["--starts", "0"], "argument --starts: must be >= 1"),
        (["--size", "-4"], "argument --size: must be >= 4"),
        (["--resolution", "0"], "argument --resolution: must be >= 4"),
        (["--iterations", "0"], "argument --iterations: must be >= 1"),
        (["--seed", "-1"], "argument --seed: must be >= 0"),
        (["--freeform", "--resolution", "12", "--out", "h.exr"], "--resolution must equal --size"),
        (["--out", "f.txt"], "--out: must be a .json file"),
        (["--plot", "p.exr"], "--plot: must be a .png file"),
    ],
)
def test_fit_bad_arguments(tmp_path, monkeypatch, capsys, extra, match):
    monkeypatch.chdir(tmp_path)
    jc.write_image(tmp_path / "t.png", np.full((8, 8), 0.5, np.float32))
    code = cli.main(["fit", "t.png", "--size", "8", "--out", "f.json", *extra])
    assert code == 2
    err = capsys.readouterr().err
    assert match in err
    _assert_one_line(err, "fit")
    assert [p.name for p in tmp_path.iterdir()] == ["t.png"]


def test_fit_unreadable_target(tmp_path, capsys):
    bad = tmp_path / "t.png"
    bad.write_bytes(b"not an image" * 20)
    assert cli.main(["fit", str(bad), "--size", "8", "--out", str(tmp_path / "f.json")]) == 2
    err = capsys.readouterr().err
    assert "target:" in err and "t.png" in err
    _assert_one_line(err, "fit")


def _fail_with(exc):
    def fail(*a, **k):
        raise exc

    return fail


@pytest.mark.parametrize(
    "exc,code,match",
    [
        (MemoryError(), 1, "out of memory"),
        (PermissionError(13, "Permission denied"), 1, "--out: [Errno 13] Permission denied"),
        (OSError(28, "No space left on device"), 1, "--out: [Errno 28] No space left on device"),
        (RuntimeError("RESOURCE_EXHAUSTED: Out of memory\nwhile allocating"), 1, "out of memory"),
        (KeyboardInterrupt(), 130, "interrupted"),
    ],
)
def test_runtime_failures_are_one_line(tmp_path, monkeypatch, capsys, exc, code, match):
    monkeypatch.setattr(jaxcaustics, "write_image", _fail_with(exc))
    out = tmp_path / "h.exr"
    assert cli.main(["simulate", "--size", "8", "--steps", "1", "--out", str(out), "--quiet"]) == code
    err = capsys.readouterr().err
    assert match in err
    _assert_one_line(err, "simulate")


@pytest.mark.parametrize(
    "setup,out,match",
    [
        (lambda d: (d / "dir.png").mkdir(), "dir.png", "--out: output path 'dir.png' is a directory"),
        (lambda d: (d / "file").write_text("x"), "file/h.png", "--out: output directory 'file' is a file"),
        (lambda d: None, "missing/h.png", "--out: output directory 'missing' does not exist"),
        (lambda d: None, "h.hdr", "--out: cannot write a 1-channel image as 'h.hdr'"),
        (lambda d: None, "h.xyz", "--out: unsupported image format '.xyz'"),
        pytest.param(lambda d: None, "/proc/h.png", "--out: output directory '/proc' is not writable",
                     marks=NEEDS_PROC),
    ],
)
def test_bad_output_paths(tmp_path, monkeypatch, capsys, setup, out, match):
    setup(tmp_path)
    monkeypatch.chdir(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    assert cli.main(["simulate", "--size", "8", "--steps", "1", "--out", out, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert match in err
    _assert_one_line(err, "simulate")
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_running_a_command_loads_only_its_registration():
    code = ("import sys; from jaxcaustics import cli; rc = cli.main(['simulate', '--help']); "
            "print(rc, 'inverse' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "0 False"


def test_bench_host_devices(tmp_path, monkeypatch, capsys):
    # In a fresh process the benchmark sees K host CPU devices (what the batched fits of
    # `bench design` and `bench inverse` shard over); in this one JAX has started already,
    # which is said, naming the option; K is bounded.
    code = ("import jax, jaxcaustics.cli as cli\n"
            "from jaxcaustics.benchmarks import water\n"
            "water.main = lambda args: print('devices', len(jax.devices())) or 0\n"
            f"print('rc', cli.main(['bench', 'water', '--host-devices', '3', '--out', {str(tmp_path)!r}]))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env={k: v for k, v in os.environ.items() if k != "XLA_FLAGS"})
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["devices", "3", "rc", "0"], r.stdout
    from jaxcaustics.benchmarks import water

    monkeypatch.setattr(water, "main", _fail_with(AssertionError("the benchmark ran")))
    jax.numpy.zeros(1).block_until_ready()
    assert cli.main(["bench", "water", "--host-devices", "2", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--host-devices must be set before JAX starts" in err, err
    _assert_one_line(err, "bench")
    assert cli.main(["bench", "water", "--host-devices", "0", "--out", str(tmp_path)]) == 2
    assert "--host-devices: must be >= 1, got 0" in capsys.readouterr().err


def test_bench_checks_out_before_running(tmp_path, monkeypatch, capsys):
    from jaxcaustics.benchmarks import water

    monkeypatch.setattr(water, "main", _fail_with(AssertionError("the benchmark ran")))
    (tmp_path / "file").write_text("x")
    cases = [(tmp_path / "file", "is a file, not a folder"), (tmp_path / "file" / "sub", "is a file")]
    if Path("/proc/self").exists():  # Linux: /proc takes no new files, even from root
        cases.append((Path("/proc/bench"), "is not writable"))
    for out, match in cases:
        assert cli.main(["bench", "water", "--quick", "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert "--out: " in err and match in err, err
        _assert_one_line(err, "bench")


def test_registry_lists_commands_and_benchmarks():
    from importlib.metadata import entry_points

    commands = {ep.name: ep.value for ep in entry_points(group=cli.COMMANDS)}
    assert commands == {"simulate": "jaxcaustics.cli:add_simulate", "bench": "jaxcaustics.cli:add_bench",
                        "fit": "inverse.cli:add_parser", "render": "render.cli:add_parser",
                        "view": "render.viewer.cli:add_parser"}
    benchmarks = {ep.name: ep.value for ep in entry_points(group=cli.BENCHMARKS)}
    assert benchmarks == {"water": "jaxcaustics.benchmarks.water:main",
                          "caustics": "jaxcaustics.benchmarks.caustics:main",
                          "renou": "jaxcaustics.benchmarks.caustics:renou_main",
                          "inverse": "inverse.bench:main",
                          "scene": "jaxcaustics.benchmarks.scene:main",
                          "render": "render.bench_frame:main",
                          "design": "inverse.bench_design:main"}
    sub = next(a for a in cli.build_parser()._actions if a.dest == "command")
    assert set(sub.choices) == {"simulate", "bench", "fit", "render", "view"}
    bench = next(a for a in sub.choices["bench"]._actions if a.dest == "what")
    assert set(bench.choices) == {"water", "caustics", "renou", "inverse", "scene", "render", "design"}


def test_broken_plugin_does_not_break_the_others(monkeypatch, capsys):
    from importlib.metadata import EntryPoint

    real = cli.entry_points

    def fake(group):
        eps = list(real(group=group))
        if group == cli.COMMANDS:
            eps.append(EntryPoint("broken", "no_such_module_xyz:add", cli.COMMANDS))
        return eps

    monkeypatch.setattr(cli, "entry_points", fake)
    assert cli.main(["simulate", "--help"]) == 0
    assert "--size" in capsys.readouterr().out
    assert cli.main(["broken"]) == 1
    err = capsys.readouterr().err
    assert "broken command is unavailable" in err and "no_such_module_xyz" in err
    _assert_one_line(err, "broken")


def test_subprocess_simulate(tmp_path):
    out = tmp_path / "h.png"
    r = _run("simulate", "--size", "16", "--steps", "3", "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    assert jc.read_image(out).shape == (16, 16)
    r = _run("simulate", "--size", "16", "--out", str(tmp_path / "nope" / "h.png"))
    assert r.returncode == 2
    assert "does not exist" in r.stderr
    _assert_one_line(r.stderr, "simulate")


def test_progress_bar_on_stderr(tmp_path, capsys):
    out = tmp_path / "h.exr"
    assert cli.main(["simulate", "--size", "16", "--steps", "4", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "simulate" in err and "4/4" in err  # tqdm's final state
    assert err.count("\r") <= 3  # not a terminal: no stream of redraws (start, end)
    assert cli.main(["simulate", "--size", "16", "--steps", "4", "--out", str(out), "--quiet"]) == 0
    assert capsys.readouterr().err == ""


def test_simulate_writes_floor_caustics(tmp_path):
    out, floor = tmp_path / "h.exr", tmp_path / "floor.exr"
    args = ["simulate", "--size", "32", "--steps", "8", "--out", str(out), "--caustics", str(floor),
            "--resolution", "48", "--depth", "0.5", "--quiet"]
    assert cli.main(args) == 0
    # refined as the drop fits model it (`model_refine`: 2 up to 128² water)
    expect = jc.floor_caustics(_reference(32, 8).height, resolution=48, depth=0.5, refine=2)
    np.testing.assert_allclose(jc.read_image(floor), np.asarray(expect), **F32)
    assert float(np.max(expect)) > 1.01  # the drops throw a visible caustic


def test_simulate_caustic_frames(tmp_path):
    out, floor = tmp_path / "h.png", tmp_path / "floor.png"
    args = ["simulate", "--size", "16", "--steps", "4", "--save-every", "2", "--out", str(out),
            "--caustics", str(floor), "--quiet"]
    assert cli.main(args) == 0
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["floor.png", "floor_0001.png", "floor_0002.png", "h.png", "h_0001.png", "h_0002.png"]


def test_unwritable_caustics_output_fails_before_work(tmp_path, capsys):
    out = tmp_path / "h.png"
    args = ["simulate", "--size", "16", "--steps", "4", "--out", str(out),
            "--caustics", str(tmp_path / "missing" / "floor.png"), "--quiet"]
    assert cli.main(args) == 2
    assert "missing" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_compile_cache_helper_opt_out_and_existing_folder(tmp_path, monkeypatch):
    """The command line turns JAX's persistent cache on in the user's cache folder, keeps a
    folder already configured, and the opt-out leaves it alone."""
    import jax

    from jaxcaustics import compile_cache

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compile_cache.default_cache_dir() == tmp_path / "jaxcaustics" / "jax"
    monkeypatch.setenv(compile_cache.OPT_OUT, "1")
    assert compile_cache.enable_compile_cache() is None
    monkeypatch.delenv(compile_cache.OPT_OUT)
    before = jax.config.jax_compilation_cache_dir
    chosen = str(tmp_path / "chosen")
    jax.config.update("jax_compilation_cache_dir", chosen)  # nothing compiles while it is set
    try:
        assert compile_cache.enable_compile_cache() == type(tmp_path)(chosen)
        assert jax.config.jax_compilation_cache_dir == chosen
        assert not (tmp_path / "jaxcaustics").exists()  # nothing made when a folder is set
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_fit_drops_auto_and_fit_time_options_parse():
    from inverse.cli import drop_count

    p = cli.build_parser(["fit"])
    args = p.parse_args(["fit", "t.png", "--drops", "auto", "--out", "f.json"])
    assert args.drops == "auto" and args.fit_time is True and args.size is None
    assert args.steps == 200  # as jaxcaustics simulate
    args = p.parse_args(["fit", "t.png", "--drops", "3", "--no-fit-time", "--out", "f.json"])
    assert args.drops == 3 and args.fit_time is False
    with pytest.raises(Exception, match=">= 1"):
        drop_count("0")
