"""The `jaxcaustics` command: help, a tiny simulate run, frames, and early failure."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import jaxcaustics
import jaxcaustics as jc
from jaxcaustics import cli
from jaxcaustics.scenes import default_drops

SCRIPT = Path(sys.executable).with_name("jaxcaustics")  # the installed console script
F32 = dict(rtol=1e-5, atol=1e-7)  # float32 rounding (fused vs single-step paths)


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


def _reference(size, steps):
    params = jc.WaterParams()
    drops = default_drops(3, None, steps)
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
        np.testing.assert_allclose(frame, np.asarray(_reference(16, steps).height), **F32)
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
        (["--size", "1"], "--size must be >= 2"),
        (["--steps", "-1"], "--steps must be >= 0"),
        (["--save-every", "0"], "--save-every must be >= 1"),
        (["--coupling", "0.6", "--attenuation", "1.0"], "stability bound"),
    ],
)
def test_bad_arguments_exit_2(tmp_path, capsys, extra, match):
    out = tmp_path / "h.png"
    code = cli.main(["simulate", "--size", "16", "--steps", "5", "--out", str(out), "--quiet", *extra])
    assert code == 2
    assert match in capsys.readouterr().err
    assert not out.exists()


def test_subprocess_simulate(tmp_path):
    out = tmp_path / "h.png"
    r = _run("simulate", "--size", "16", "--steps", "3", "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    assert jc.read_image(out).shape == (16, 16)
    r = _run("simulate", "--size", "16", "--out", str(tmp_path / "nope" / "h.png"))
    assert r.returncode == 2
    assert "does not exist" in r.stderr


def test_progress_bar_on_stderr(tmp_path, capsys):
    out = tmp_path / "h.exr"
    assert cli.main(["simulate", "--size", "16", "--steps", "4", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "simulate [" in err and "4/4" in err


def test_simulate_writes_floor_caustics(tmp_path):
    out, floor = tmp_path / "h.exr", tmp_path / "floor.exr"
    args = ["simulate", "--size", "32", "--steps", "8", "--out", str(out), "--caustics", str(floor),
            "--resolution", "48", "--depth", "0.5", "--quiet"]
    assert cli.main(args) == 0
    expect = jc.floor_caustics(_reference(32, 8).height, resolution=48, depth=0.5)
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
