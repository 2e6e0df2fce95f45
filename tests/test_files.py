"""Atomic, verified writes: a failure never replaces a good file; a full disk raises `OSError`.

The full-disk tests run a child Python in a private mount namespace over a 64 KiB tmpfs that
is filled up (root with `unshare` and `mount`); elsewhere, in an ordinary folder, where
"filling the disk" lowers the process's file-size limit to 64 bytes (`RLIMIT_FSIZE`, `SIGXFSZ`
ignored: a later write past it fails with `EFBIG`, as one on a full disk fails with `ENOSPC`).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from jaxcaustics import files


# -- the helpers, on an ordinary disk ---------------------------------------------------------


def test_write_json_roundtrip_and_replace(tmp_path):
    path = tmp_path / "a.json"
    files.write_json(path, {"x": [1, 2.5], "s": "é"})
    files.write_json(path, {"y": None})
    assert json.loads(path.read_text("utf-8")) == {"y": None}
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]
    assert os.stat(path).st_mode & 0o777 == 0o644


def test_write_json_unserialisable_leaves_old_file(tmp_path):
    path = tmp_path / "a.json"
    files.write_json(path, {"ok": 1})
    with pytest.raises(TypeError):
        files.write_json(path, {"bad": object()})
    assert json.loads(path.read_text()) == {"ok": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]


@pytest.mark.parametrize("failure", ["empty", "verify"])
def test_atomic_path_refuses_bad_file(tmp_path, failure):
    path = tmp_path / "a.bin"
    path.write_bytes(b"good")

    def verify(tmp):
        raise OSError("read back differs (simulated)")

    with pytest.raises(OSError, match=r"cannot write '.*a\.bin'") as info:
        with files.atomic_path(path, verify if failure == "verify" else None) as tmp:
            if failure == "verify":
                Path(tmp).write_bytes(b"bad")
    assert "0 bytes" in str(info.value) if failure == "empty" else "simulated" in str(info.value)
    assert path.read_bytes() == b"good"
    assert [p.name for p in tmp_path.iterdir()] == ["a.bin"]


def test_atomic_path_error_in_block_names_target(tmp_path):
    path = tmp_path / "a.bin"
    with pytest.raises(OSError, match=r"a\.bin.*No space left"):
        with files.atomic_path(path):
            raise OSError(28, "No space left on device")
    assert list(tmp_path.iterdir()) == []


def test_write_bytes(tmp_path):
    path = tmp_path / "a.bin"
    files.write_bytes(path, b"\x00\x01abc")
    assert path.read_bytes() == b"\x00\x01abc"
    with pytest.raises(ValueError, match="empty"):
        files.write_bytes(path, b"")
    assert path.read_bytes() == b"\x00\x01abc"


def test_check_output_folder(tmp_path):
    assert files.check_output_folder(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()  # nothing created
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match="is a file, not a folder"):
        files.check_output_folder(tmp_path / "f")
    with pytest.raises(ValueError, match="'.*f' is a file"):
        files.check_output_folder(tmp_path / "f" / "sub")


def test_check_output_dir_file_as_folder(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match="is a file, not a directory"):
        files.check_output_dir(tmp_path / "f" / "a.png")


def test_check_distinct_sees_links(tmp_path):
    from jaxcaustics.options import check_distinct

    a = tmp_path / "a.png"
    check_distinct([("--out", a), ("--caustics", tmp_path / "b.png")], [("target", tmp_path / "t.png")])
    with pytest.raises(ValueError, match="--caustics .* is the same file as --out"):
        check_distinct([("--out", a), ("--caustics", tmp_path / "." / "a.png")])
    a.write_text("x")
    os.link(a, tmp_path / "hard.png")
    os.symlink(a, tmp_path / "soft.png")
    (tmp_path / "dir").mkdir()
    os.symlink(tmp_path / "dir", tmp_path / "linked")
    for other in ("hard.png", "soft.png"):
        with pytest.raises(ValueError, match=f"--out '.*{other}' would overwrite the input target"):
            check_distinct([("--out", tmp_path / other)], [("target", a)])
    with pytest.raises(ValueError, match="same file"):
        check_distinct([("--out", tmp_path / "dir" / "h.png"), ("--plot", tmp_path / "linked" / "h.png")])


# -- a full disk ------------------------------------------------------------------------------

CHILD_PRELUDE = """
import json, os, resource, signal, subprocess, sys
import numpy as np
d = sys.argv[1]
size_limit = sys.argv[2:] == ["size-limit"]  # no tmpfs (see the module docstring)
if size_limit:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG

def fill():
    # the rest of the file system, until the disk is full (unbuffered: no flush at close)
    fd = os.open(os.path.join(d, "filler"), os.O_WRONLY | os.O_CREAT)
    if size_limit:  # from now on no file grows past 64 bytes, in this process and its children
        os.close(fd)  # (64: `tempfile`'s probe of a writable folder still passes)
        resource.setrlimit(resource.RLIMIT_FSIZE, (64, 64))
        return
    try:
        for chunk in (4096, 512, 1):
            try:
                while True:
                    os.write(fd, b"x" * chunk)
            except OSError:
                pass
    finally:
        os.close(fd)

def report(**kw):
    kw["left"] = sorted(os.listdir(d))
    print("RESULT " + json.dumps(kw))
"""


def _tmpfs_mountable(mnt) -> bool:
    """Whether a 64 KiB tmpfs mounts on `mnt` in a private mount namespace (root, `unshare`)."""
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-m", "sh", "-c", 'mount -t tmpfs -o size=64k tmpfs "$0"', str(mnt)],
                           capture_output=True, text=True, timeout=60)
    return probe.returncode == 0


def _full_disk(tmp_path, body: str) -> dict:
    """Run `body` (after `CHILD_PRELUDE`) in a child Python whose `d` is a 64 KiB tmpfs, or
    where none mounts, a folder in a process whose `fill()` lowers the file-size limit."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    code = CHILD_PRELUDE + textwrap.dedent(body)
    if _tmpfs_mountable(mnt):
        cmd = ["unshare", "-m", "sh", "-c", 'mount -t tmpfs -o size=64k tmpfs "$0" && exec "$1" -c "$2" "$0"',
               str(mnt), sys.executable, code]
    else:
        cmd = [sys.executable, "-c", code, str(mnt), "size-limit"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, PYTHONDONTWRITEBYTECODE="1"))
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    assert r.returncode == 0 and lines, f"child failed ({r.returncode}):\n{r.stdout}\n{r.stderr}"
    return json.loads(lines[-1][len("RESULT "):])


def _assert_survived(result, name):
    assert result["raised"] == "OSError", result
    assert name in result["message"], result  # names the final path, not the temporary file
    assert result["intact"], result
    assert result["left"] == sorted([name, "filler"]), result  # no temporary file left


@pytest.mark.parametrize("name", ["good.png", "good.exr"])
def test_full_disk_image_keeps_good_file(tmp_path, name):
    result = _full_disk(tmp_path, f"""
        import jaxcaustics as jc
        path = os.path.join(d, {name!r})
        old = np.linspace(0, 1, 16 * 16, dtype=np.float32).reshape(16, 16)
        jc.write_image(path, old)
        before = open(path, "rb").read()
        fill()
        new = np.random.default_rng(0).uniform(0, 1, (96, 96)).astype(np.float32)
        try:
            jc.write_image(path, new)
            report(raised=None, message="", intact=False)
        except Exception as e:
            report(raised=type(e).__name__, message=str(e),
                   intact=open(path, "rb").read() == before and jc.read_image(path).shape == (16, 16))
    """)
    _assert_survived(result, name)


def test_full_disk_json_keeps_good_file(tmp_path):
    result = _full_disk(tmp_path, """
        from jaxcaustics.files import write_json
        path = os.path.join(d, "good.json")
        write_json(path, {"good": True})
        before = open(path, "rb").read()
        fill()
        try:
            write_json(path, {"values": list(range(20000))})
            report(raised=None, message="", intact=False)
        except Exception as e:
            report(raised=type(e).__name__, message=str(e),
                   intact=open(path, "rb").read() == before and json.load(open(path)) == {"good": True})
    """)
    _assert_survived(result, "good.json")


def test_full_disk_cli_keeps_good_file(tmp_path):
    script = Path(sys.executable).with_name("jaxcaustics")
    assert script.is_file(), f"console script not installed at {script}"
    result = _full_disk(tmp_path, f"""
        import jaxcaustics as jc
        path = os.path.join(d, "good.exr")
        jc.write_image(path, np.ones((8, 8), np.float32))
        before = open(path, "rb").read()
        fill()
        r = subprocess.run([{str(script)!r}, "simulate", "--size", "96", "--steps", "2", "--out", path,
                            "--quiet"], capture_output=True, text=True)
        report(raised="OSError" if r.returncode == 1 else r.returncode, message=r.stderr,
               intact=open(path, "rb").read() == before)
    """)
    _assert_survived(result, "good.exr")
    lines = result["message"].strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxcaustics simulate: error: --out:"), lines
    assert "Traceback" not in result["message"]
