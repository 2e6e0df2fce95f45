"""Image I/O: roundtrips, quantisation, clear errors, atomic writes."""

from __future__ import annotations

import os
import types

import numpy as np
import OpenImageIO as oiio
import pytest

import jaxcaustics as jc
from jaxcaustics import image


def _gray(seed=0, shape=(17, 23)):
    return np.random.default_rng(seed).uniform(0, 1, shape).astype(np.float32)


def _rgb(seed=0, shape=(17, 23, 3)):
    return np.random.default_rng(seed).uniform(0, 1, shape).astype(np.float32)


@pytest.mark.parametrize("make", [_gray, _rgb])
def test_exr_roundtrip_bit_exact(tmp_path, make):
    a = make() * 7.0 - 3.0  # floats outside [0, 1] and negative are kept
    a.flat[0], a.flat[1] = 1e-30, 3.0e30
    path = tmp_path / "a.exr"
    jc.write_image(path, a)
    b = jc.read_image(path)
    assert b.dtype == np.float32 and b.shape == a.shape
    np.testing.assert_array_equal(b, a)


@pytest.mark.parametrize("bits", [8, 16])
@pytest.mark.parametrize("make", [_gray, _rgb])
def test_png_roundtrip_quantisation(tmp_path, make, bits):
    a = make(1)
    path = tmp_path / "a.png"
    jc.write_image(path, a, bits=bits)
    b = jc.read_image(path)
    assert b.dtype == np.float32 and b.shape == a.shape
    step = 1.0 / (2**bits - 1)
    err = np.abs(b.astype(np.float64) - a)
    assert err.max() <= 0.5 * step * (1 + 1e-5)
    assert err.max() > 0.01 * step  # really quantised (random data is not on the grid)
    spec = oiio.ImageInput.open(str(path))
    try:
        assert spec.spec().format == oiio.TypeDesc("uint8" if bits == 8 else "uint16")
    finally:
        spec.close()


def test_png_clips_to_unit_range(tmp_path):
    a = np.array([[-0.5, 0.0], [1.0, 2.5]], np.float32)
    jc.write_image(tmp_path / "c.png", a)
    np.testing.assert_array_equal(jc.read_image(tmp_path / "c.png"), np.clip(a, 0, 1))


def test_png_bad_bits(tmp_path):
    with pytest.raises(ValueError, match="bits must be 8 or 16"):
        jc.write_image(tmp_path / "a.png", _gray(), bits=12)
    assert not any(tmp_path.iterdir())


def test_missing_file(tmp_path):
    path = tmp_path / "nope.png"
    with pytest.raises(ValueError, match="nope.png"):
        jc.read_image(path)


@pytest.mark.parametrize("name", ["bad.png", "bad.exr", "bad.xyz"])
def test_unreadable_file(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(b"this is not an image\x00\x01\x02" * 10)
    with pytest.raises(ValueError, match=name.replace(".", r"\.")):
        jc.read_image(path)


def test_directory_is_not_an_image(tmp_path):
    d = tmp_path / "dir.png"
    d.mkdir()
    with pytest.raises(ValueError, match="dir.png"):
        jc.read_image(d)


def test_unsupported_extension_on_write(tmp_path):
    path = tmp_path / "a.xyz"
    with pytest.raises(ValueError, match=r"unsupported image format '\.xyz'"):
        jc.write_image(path, _gray())
    with pytest.raises(ValueError, match="needs an extension"):
        jc.write_image(tmp_path / "noext", _gray())
    assert not any(tmp_path.iterdir())


def test_missing_output_directory(tmp_path):
    path = tmp_path / "missing" / "a.png"
    with pytest.raises(ValueError, match="missing"):
        jc.write_image(path, _gray())
    assert not (tmp_path / "missing").exists()


def test_output_path_is_a_directory(tmp_path):
    d = tmp_path / "out.exr"
    d.mkdir()
    with pytest.raises(ValueError, match="is a directory"):
        jc.write_image(d, _gray())
    assert list(d.iterdir()) == [] and [p.name for p in tmp_path.iterdir()] == ["out.exr"]


@pytest.mark.parametrize(
    "array,match",
    [
        (np.zeros((4, 4, 5), np.float32), r"\(H, W\) or \(H, W, C\) with C <= 4"),
        (np.zeros((4,), np.float32), r"\(H, W\) or \(H, W, C\)"),
        (np.zeros((0, 4), np.float32), "non-empty"),
        (np.full((4, 4), np.nan, np.float32), "finite"),
    ],
)
def test_bad_arrays(tmp_path, array, match):
    with pytest.raises(ValueError, match=match):
        jc.write_image(tmp_path / "a.exr", array)
    assert not any(tmp_path.iterdir())


def _failing_oiio(mode):
    """A stand-in for the OpenImageIO module whose writer fails midway through `write_image`."""

    class Output:
        def __init__(self, real):
            self._real = real

        def open(self, name, spec):
            return self._real.open(name, spec)  # the temporary file now exists on disk

        def write_image(self, pixels):
            # a partial write: scanlines go out, then the write fails
            self._real.write_scanline(0, 0, np.ascontiguousarray(pixels[0]))
            if mode == "raise":
                raise OSError("disk full (simulated)")
            return False

        def close(self):
            return self._real.close()

        def geterror(self):
            return self._real.geterror()

    class ImageOutput:
        @staticmethod
        def create(name):
            real = oiio.ImageOutput.create(name)
            return None if real is None else Output(real)

    fake = types.SimpleNamespace(**{k: getattr(oiio, k) for k in dir(oiio) if not k.startswith("__")})
    fake.ImageOutput = ImageOutput
    return fake


@pytest.mark.parametrize("mode", ["raise", "false"])
@pytest.mark.parametrize("name", ["a.png", "a.exr"])
def test_failed_write_is_atomic(tmp_path, monkeypatch, mode, name):
    target = tmp_path / name
    old = _gray(5)
    jc.write_image(target, old)
    before = target.read_bytes()
    monkeypatch.setattr(image, "oiio", _failing_oiio(mode))
    with pytest.raises(OSError):
        jc.write_image(target, _gray(6))
    # nothing left behind but the untouched original
    assert [p.name for p in tmp_path.iterdir()] == [name]
    assert target.read_bytes() == before
    new = tmp_path / ("b" + target.suffix)
    with pytest.raises(OSError):
        jc.write_image(new, _gray(6))
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]


def test_successful_write_replaces_and_leaves_no_temp(tmp_path):
    target = tmp_path / "a.exr"
    jc.write_image(target, _gray(1))
    jc.write_image(target, _gray(2))
    np.testing.assert_array_equal(jc.read_image(target), _gray(2))
    assert [p.name for p in tmp_path.iterdir()] == ["a.exr"]
    assert os.stat(target).st_mode & 0o777 == 0o644
