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


def _wrong_pixels_oiio():
    """A stand-in for OpenImageIO whose writer reports success but stores other pixels."""

    class Output:
        def __init__(self, real):
            self._real = real

        def open(self, name, spec):
            return self._real.open(name, spec)

        def write_image(self, pixels):
            return self._real.write_image(np.ascontiguousarray(pixels[::-1]))  # flipped rows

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


@pytest.mark.parametrize("name", ["a.png", "a.exr"])
def test_write_is_verified_against_the_data(tmp_path, monkeypatch, name):
    target = tmp_path / name
    jc.write_image(target, _gray(5))
    before = target.read_bytes()
    monkeypatch.setattr(image, "oiio", _wrong_pixels_oiio())
    with pytest.raises(OSError, match=rf"cannot write '.*{name}'.*differ"):
        jc.write_image(target, _gray(6))
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == [name]


def test_format_that_cannot_hold_the_channels_is_refused_before_writing(tmp_path):
    with pytest.raises(ValueError, match=r"cannot write a 1-channel image as '.*a\.hdr'"):
        jc.write_image(tmp_path / "a.hdr", _gray())
    with pytest.raises(ValueError, match="1-channel"):
        image.check_writable(tmp_path / "a.hdr", 1)
    assert image.check_writable(tmp_path / "a.hdr", 3) == tmp_path / "a.hdr"
    assert list(tmp_path.iterdir()) == []


def test_lossy_format_is_checked_by_shape(tmp_path):
    a = _rgb(3) * 4.0  # RGBE (.hdr) keeps about 8 bits of mantissa: not value for value
    jc.write_image(tmp_path / "a.hdr", a)
    b = jc.read_image(tmp_path / "a.hdr")
    assert b.shape == a.shape
    np.testing.assert_allclose(b, a, rtol=2.0**-7, atol=4.0 * 2.0**-8)


def test_heights_and_caustics_to_image():
    h = np.array([[-0.2, 0.0], [0.1, 0.2]])
    np.testing.assert_array_equal(image.heights_to_image(h, "h.exr"), h)
    np.testing.assert_allclose(image.heights_to_image(h, "h.png"), [[0.0, 0.5], [0.75, 1.0]])
    np.testing.assert_array_equal(image.heights_to_image(np.zeros((2, 2)), "h.png"), np.full((2, 2), 0.5))
    c = np.array([[0.0, 1.0], [2.0, 3.0]])
    np.testing.assert_array_equal(image.caustics_to_image(c, "c.exr"), c)
    np.testing.assert_allclose(image.caustics_to_image(c, "c.png"), c / 2)


def _figure():
    from matplotlib.figure import Figure

    fig = Figure(figsize=(2, 1.5))
    fig.add_subplot().plot([0, 1], [1, 0])
    return fig


def test_write_figure_atomic(tmp_path):
    path = tmp_path / "f.png"
    image.write_figure(path, _figure(), dpi=50)
    img = jc.read_image(path)
    assert img.shape == (75, 100, 4)
    assert [p.name for p in tmp_path.iterdir()] == ["f.png"]
    with pytest.raises(ValueError, match=r"unsupported figure format '\.xyz'"):
        image.write_figure(tmp_path / "f.xyz", _figure())
    with pytest.raises(ValueError, match="does not exist"):
        image.write_figure(tmp_path / "missing" / "f.png", _figure())
    assert [p.name for p in tmp_path.iterdir()] == ["f.png"]


def test_fit_summary_figure(tmp_path):
    from inverse.plot import summary_figure, write_summary

    rng = np.random.default_rng(0)
    img, target = rng.uniform(0.5, 1.5, (8, 8)), rng.uniform(0.5, 1.5, (8, 8))
    history = np.geomspace(1.0, 1e-3, 30)
    fig = summary_figure(img, target, history, stage_ends=(9, 29))
    fitted, tgt, loss = fig.axes[:3]
    assert (fitted.get_title(), tgt.get_title(), loss.get_title()) == ("fitted caustic", "target", "convergence")
    assert loss.get_yscale() == "log" and loss.get_xlabel() == "iteration" and loss.get_ylabel() == "loss"
    np.testing.assert_array_equal(loss.lines[0].get_ydata(), history)
    assert [ln.get_xdata()[0] for ln in loss.lines[1:]] == [9]  # the stage end between the two stages
    np.testing.assert_array_equal(fitted.images[0].get_array(), img)
    assert fitted.images[0].get_clim() == (0.0, target.max())
    path = tmp_path / "fit.png"
    write_summary(path, img, target, history, (9, 29), dpi=40)
    assert jc.read_image(path).ndim == 3 and [p.name for p in tmp_path.iterdir()] == ["fit.png"]


def test_caustics_pareto_figure(tmp_path):
    from jaxcaustics.benchmarks import caustics as bench

    rows = [dict(time_s=t, caustic_error=e, option=o, n=n, r=2 * n, default=True)
            for t, e, o, n in ((1e-3, 0.2, "a", 32), (2e-3, 0.1, "a", 64), (3e-3, 0.15, "b", 64),
                               (1e-2, 0.05, "b", 128))]
    fig = bench.pareto_figure(rows)
    ax = fig.axes[0]
    assert ax.get_xscale() == "log" and ax.get_yscale() == "log"
    assert "time" in ax.get_xlabel() and "error" in ax.get_ylabel()
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["a", "b", "Pareto front"]
    front = ax.lines[0]
    np.testing.assert_allclose(front.get_xdata(), [1.0, 2.0, 10.0])  # ms; (3 ms, 15 %) is dominated
    assert sorted(t.get_text() for t in ax.texts) == ["128/256", "32/64", "64/128", "64/128"]
    bench._plot(rows, tmp_path / "caustics.png")
    assert jc.read_image(tmp_path / "caustics.png").ndim == 3
    assert [p.name for p in tmp_path.iterdir()] == ["caustics.png"]
