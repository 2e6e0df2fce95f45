"""Viewer server tests without a browser: page, frames, clicks, bad messages, ports."""

from __future__ import annotations

import asyncio
import base64
import io
import json
import socket
import subprocess
import sys
import time

import aiohttp
import numpy as np
import pytest
from PIL import Image

pytest.importorskip("aiohttp")

import jax.numpy as jnp  # noqa: E402
import jaxcaustics as jc  # noqa: E402
from render.viewer import Renderer, TopDownRenderer, make_renderer  # noqa: E402
from render.viewer.renderer import RENDERERS  # noqa: E402
from render.viewer.messages import MessageError, parse  # noqa: E402
from render.viewer.pool import Pool  # noqa: E402
from render.viewer.server import Viewer, ViewerError  # noqa: E402
from viewer_support import Page, ServerThread, fake_current, fake_fitter, png_pixels  # noqa: E402

FRAME = 128
WATER = 32


@pytest.fixture(scope="module")
def server():
    viewer = Viewer(TopDownRenderer(FRAME), Pool(WATER), port=0, fitter=fake_fitter)
    with ServerThread(viewer) as s:
        yield s


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 60))


# -- renderer protocol --------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(RENDERERS))
def test_registered_renderers_follow_the_protocol(name):
    """Every renderer `--renderer` can name (the 3-D one too, once registered)."""
    r = make_renderer(name, 64)
    assert isinstance(r, Renderer)
    w, h = r.size
    state = jc.simulate(jc.add_drop(jc.rest_state(WATER), (0.2, -0.1), 0.2, 0.03), jc.WaterParams(), 4)
    # Orbit first: the 3-D renderer's last frame below (new sun, chromatic) then has the camera
    # of its first, whose rasteriser budgets (static shapes) are compiled already.
    r.orbit(0.2, -0.1)
    for below in (False, True):
        r.set_view(below)
        rgb, timings = r.render(state)
        assert rgb.shape == (h, w, 3) and rgb.dtype == np.float32 and np.all(np.isfinite(rgb))
        assert timings and all(isinstance(v, float) and v >= 0 for v in timings.values())
        hits = 0
        for x, z in [(0.0, 0.0), (0.5, -0.25), (-0.7, 0.6)]:
            p = r.project(x, 0.0, z)
            if p is not None and 0 <= p[0] < w and 0 <= p[1] < h:
                assert r.unproject(*p) == pytest.approx((x, z), abs=1e-4)
                hits += 1
        assert hits >= 1, "the pool centre region should be in view"
    r.set_view(False)
    sun = r.sun.copy() if hasattr(r, "sun") else None
    with pytest.raises(ValueError):
        r.set_sun([0.0, 1.0, 0.0])  # pointing up
    if sun is not None:
        assert np.array_equal(r.sun, sun)
    r.set_sun([0.1, -1.0, 0.0])
    r.set_chromatic(True)
    assert r.render(state)[0].shape == (h, w, 3)
    with pytest.raises(ValueError, match="renderer must be"):
        make_renderer("raytracer", 64)


def test_topdown_flat_water_lights_the_floor_evenly():
    r = TopDownRenderer(64)
    assert make_renderer("topdown", 64).size == (64, 64)
    rgb, timings = r.render(jc.rest_state(WATER))
    assert set(timings) == {"caustics", "shade"}
    inside = rgb[8:56, 8:56].reshape(-1, 3)
    assert np.ptp(np.max(inside, axis=1)) > 0  # grout lines differ from tiles
    assert np.isclose(np.median(inside[:, 1]), inside[:, 1].max(), rtol=1e-6)


@pytest.mark.parametrize("below", [False, True])
def test_unprojection_is_exact_and_inverts_projection(below):
    r = TopDownRenderer(100, extent=1.25)
    r.set_view(below)
    # Pixel centres follow the grid convention over [-extent, extent].
    for j, i in [(0, 0), (37, 61), (50, 50), (99, 99)]:
        hit = r.unproject(j + 0.5, i + 0.5)
        x = -1.25 + (j + 0.5) * 2.5 / 100
        z = -1.25 + (i + 0.5) * 2.5 / 100
        if abs(x) > 1 or abs(z) > 1:
            assert hit is None
        else:
            assert hit == pytest.approx((-x if below else x, z), abs=1e-12)
    for x, z in [(0.3, -0.4), (-0.99, 0.99), (0.0, 0.0)]:
        assert r.unproject(*r.project(x, 0.0, z)) == pytest.approx((x, z), abs=1e-12)
    assert r.unproject(1.0, 1.0) is None  # the deck corner misses the pool


def test_drop_brightens_the_frame_where_it_projects():
    r = TopDownRenderer(FRAME)
    state = jc.rest_state(WATER)
    before, _ = r.render(state)
    x, z = 0.4, -0.3
    after, _ = r.render(jc.simulate(jc.add_drop(state, (x, z), 0.15, 0.05), jc.WaterParams(), 8))
    diff = np.abs(after - before).sum(-1)
    px, py = r.project(x, 0.0, z)
    yy, xx = np.nonzero(diff > 0.1 * diff.max())
    assert abs(np.mean(xx) + 0.5 - px) < 4 and abs(np.mean(yy) + 0.5 - py) < 4


def test_sun_and_chromatic_settings():
    r = TopDownRenderer(32)
    with pytest.raises(ValueError, match="above the horizon"):
        r.set_sun([1.0, -0.1, 0.0])
    assert r.sun.tolist() == [0.0, -1.0, 0.0]  # unchanged
    r.set_sun([0.2, -1.0, 0.1])
    assert np.isclose(np.linalg.norm(r.sun), 1.0)
    state = jc.simulate(jc.add_drop(jc.rest_state(WATER), (0.0, 0.0), 0.2, 0.05), jc.WaterParams(), 6)
    mono, _ = r.render(state)
    r.set_chromatic(True)
    rgb, _ = r.render(state)
    inside = (slice(4, 28), slice(4, 28))
    # One index of refraction: red and blue light land alike; three: colour fringes.
    lit = (mono[inside].min(-1) > 1e-3) & (rgb[inside].min(-1) > 1e-3)
    fringes = (rgb[inside][..., 0] / rgb[inside][..., 2]) / (mono[inside][..., 0] / mono[inside][..., 2])
    assert lit.mean() > 0.5 and np.ptp(np.log(fringes[lit])) > 1e-2


def test_tone_map_table_matches_the_srgb_curve():
    from render.output import WHITE
    from render.viewer.frames import to_srgb, to_uint8

    rgb = np.random.default_rng(0).uniform(-0.5, 2 * WHITE, (64, 64, 3)).astype(np.float32)
    exact = np.round(to_srgb(rgb) * 255).astype(int)
    assert np.abs(to_uint8(rgb).astype(int) - exact).max() <= 1
    # Black stays black, the tone map's white and above are display white, mid-grey is in between.
    assert to_uint8(np.array([[[0.0, WHITE, 3 * WHITE]]], np.float32)).tolist() == [[[0, 255, 255]]]
    assert 100 < int(to_uint8(np.array([[[0.18, 0.18, 0.18]]], np.float32))[0, 0, 0]) < 140


# -- messages -----------------------------------------------------------------------------

@pytest.mark.parametrize("text, match", [
    ("{not json", "malformed JSON"),
    ("[1, 2]", "JSON object"),
    ('{"type": "explode"}', "unknown message type"),
    ('{"x_px": 3}', "unknown message type"),
    ('{"type": "click", "x_px": 500, "y_px": 3, "strength": 0.05, "radius": 0.1}', "outside the"),
    ('{"type": "click", "x_px": -1, "y_px": 3, "strength": 0.05, "radius": 0.1}', "outside the"),
    ('{"type": "click", "x_px": 60, "y_px": 60, "strength": 50, "radius": 0.1}', "strength must be in"),
    ('{"type": "click", "x_px": 60, "y_px": 60, "strength": 0.05, "radius": 1e9}', "radius must be in"),
    ('{"type": "click", "x_px": 60, "y_px": 60, "strength": "big", "radius": 0.1}', "finite number"),
    ('{"type": "click", "x_px": true, "y_px": 60, "strength": 0.05, "radius": 0.1}', "finite number"),
    ('{"type": "click", "x_px": 60, "strength": 0.05, "radius": 0.1}', "missing field"),
    ('{"type": "click", "x_px": NaN, "y_px": 60, "strength": 0.05, "radius": 0.1}', "finite number"),
    ('{"type": "view", "below": "yes"}', "true or false"),
    ('{"type": "sun", "dir": [0, -1]}', "3 finite numbers"),
    ('{"type": "step", "n": 1e6}', "integer"),
    ('{"type": "step", "n": 100000}', "must be in"),
    ('{"type": "save", "format": "bmp"}', "must be one of"),
    ('{"type": "record", "frames": 0}', "must be in"),
    ('{"type": "fit", "image": "", "mode": "drops"}', "base64"),
    ('{"type": "fit", "image": "AAAA", "mode": "magic"}', "must be one of"),
])
def test_parse_refuses_bad_messages(text, match):
    with pytest.raises(MessageError, match=match):
        parse(text, (FRAME, FRAME))


# -- the server -----------------------------------------------------------------------------

def test_page_and_script_are_served(server):
    async def go():
        async with aiohttp.ClientSession() as s:
            async with s.get(server.url) as r:
                assert r.status == 200 and "text/html" in r.headers["Content-Type"]
                html = await r.text()
            assert '<canvas id="view"' in html and "/static/viewer.js" in html
            async with s.get(server.url + "static/viewer.js") as r:
                assert r.status == 200
                js = await r.text()
            assert "new WebSocket" in js and '"ack"' in js
            async with s.get(server.url + "static/viewer.css") as r:
                assert r.status == 200
            async with s.get(server.url + "static/../server.py") as r:
                assert r.status in (403, 404)
    run(go())


def test_websocket_from_another_origin_is_refused(server):
    async def go():
        async with aiohttp.ClientSession() as s:
            with pytest.raises(aiohttp.WSServerHandshakeError) as e:
                await s.ws_connect(server.url + "ws", origin="http://evil.example")
            assert e.value.status == 403
            ws = await s.ws_connect(server.url + "ws", origin=server.url.rstrip("/"))
            assert (await ws.receive_json(timeout=10))["type"] == "hello"
            await ws.close()
    run(go())


def test_frames_are_decodable_one_in_flight(server):
    async def go():
        async with Page(server.port) as page:
            assert (page.hello["width"], page.hello["height"]) == (FRAME, FRAME)
            meta, pixels = await page.frame(ack=False)
            assert pixels.shape == (FRAME, FRAME, 3)
            assert {"caustics", "shade", "encode"} <= set(meta["timings"])
            assert pixels[FRAME // 2, FRAME // 2].sum() > 0
            # Unacked: nothing more arrives even though the water keeps moving.
            with pytest.raises(asyncio.TimeoutError):
                await page.next(timeout=0.6)
            await page.send({"type": "ack", "seq": meta["seq"]})
            meta2, _ = await page.frame()
            assert meta2["seq"] > meta["seq"] and meta2["age_ms"] < 500
    run(go())


def test_click_drops_at_the_unprojected_world_position(server):
    viewer = server.viewer
    r = viewer.renderer

    async def go():
        async with Page(server.port) as page:
            await page.send({"type": "pause", "on": True})
            await page.json("state")
            await page.send({"type": "reset"})
            await asyncio.sleep(0.1)
            x, z = 0.28125, -0.46875  # a water cell centre at N = 32: -1 + (j + 0.5)·2/32
            px, py = r.project(x, 0.0, z)
            before = np.asarray(viewer.pool.state.height)
            await page.send({"type": "click", "x_px": px, "y_px": py, "strength": 0.05,
                             "radius": 0.2})
            drop = await page.json("drop")
            assert (drop["x"], drop["z"]) == pytest.approx((x, z), abs=1e-9)
            rise = np.asarray(viewer.pool.state.height) - before
            i, j = np.unravel_index(np.argmax(rise), rise.shape)
            cx, cz = jc.cell_centers(WATER)[j], jc.cell_centers(WATER)[i]
            assert (cx, cz) == pytest.approx((x, z), abs=1e-6)
            assert rise[i, j] == pytest.approx(0.05, rel=1e-5)
            await page.send({"type": "pause", "on": False})
            await page.json("state")
    run(go())


BAD = [
    "{oops",
    json.dumps({"type": "teleport"}),
    json.dumps({"type": "click", "x_px": FRAME + 5, "y_px": 10, "strength": 0.05, "radius": 0.1}),
    json.dumps({"type": "click", "x_px": 1, "y_px": 1, "strength": 0.05, "radius": 0.1}),  # deck
    json.dumps({"type": "click", "x_px": 64, "y_px": 64, "strength": 3.0, "radius": 0.1}),
    json.dumps({"type": "click", "x_px": 64, "y_px": 64, "strength": 0.05, "radius": -0.1}),
    json.dumps({"type": "click", "x_px": "64", "y_px": 64, "strength": 0.05, "radius": 0.1}),
    json.dumps({"type": "sun", "dir": [1.0, 0.0, 0.0]}),  # horizontal sun
    json.dumps({"type": "sun", "dir": [0.0, 1.0, 0.0]}),  # pointing up
    json.dumps({"type": "view", "below": 1}),
    json.dumps({"type": "chromatic"}),
    json.dumps({"type": "fit", "image": "bm90IGFuIGltYWdl", "mode": "drops"}),
]


def test_bad_messages_get_an_error_and_change_nothing(server):
    viewer = server.viewer

    async def go():
        async with Page(server.port) as page:
            await page.send({"type": "pause", "on": True})
            await page.json("state")
            await asyncio.sleep(0.1)
            version, height = viewer.pool.version, np.asarray(viewer.pool.state.height)
            settings = (viewer.renderer.sun.tolist(), viewer.renderer.below,
                        viewer.renderer.chromatic, dict(viewer.view))
            for text in BAD:
                await page.send(text)
                reply = await page.json("error")
                assert reply["message"]
            await page.ws.send_bytes(b"\x00\x01")
            assert (await page.json("error"))["message"]
            assert viewer.pool.version == version
            assert np.array_equal(np.asarray(viewer.pool.state.height), height)
            assert settings == (viewer.renderer.sun.tolist(), viewer.renderer.below,
                                viewer.renderer.chromatic, dict(viewer.view))
            await page.send({"type": "pause", "on": False})
            await page.json("state")
    run(go())


def test_drops_that_would_flood_the_pool_are_refused():
    pool = Pool(16, max_height=0.1)
    pool.drop(0.0, 0.0, 0.3, 0.08)
    version, height = pool.version, np.asarray(pool.state.height)
    with pytest.raises(ValueError, match=r"would rise to 0\.1[2-6]\d* > 0\.1 world units"):
        pool.drop(0.0, 0.0, 0.3, 0.08)
    assert pool.version == version and np.array_equal(np.asarray(pool.state.height), height)


def test_listens_on_loopback_and_exits_when_the_last_page_closes():
    async def go():
        viewer = Viewer(TopDownRenderer(32), Pool(16), port=0, exit_on_close=True, grace=0.1,
                        warm_up=False)
        assert viewer.host == "127.0.0.1"
        exited = asyncio.Event()
        viewer.on_exit = exited.set
        port = await viewer.start()
        try:
            assert viewer._runner.addresses[0][:2] == ("127.0.0.1", port)
            async with Page(port) as page:
                await page.frame()
            await asyncio.wait_for(exited.wait(), 5)
        finally:
            await viewer.stop()
    run(go())


def test_settings_reach_every_page(server):
    viewer = server.viewer

    async def go():
        async with Page(server.port) as a, Page(server.port) as b:
            await a.send({"type": "chromatic", "on": True})
            sa, sb = await a.json("state"), await b.json("state")
            assert sa["chromatic"] and sb["chromatic"] and viewer.renderer.chromatic
            await b.send({"type": "sun", "dir": [0.3, -1.0, 0.0]})
            assert (await a.json("state"))["sun"] == [0.3, -1.0, 0.0]
            await b.send({"type": "orbit", "dyaw": 0.1, "dpitch": 0.0})
            await b.send({"type": "view", "below": True})
            assert (await a.json("state"))["below"]
            _, pixels = await a.frame()
            assert pixels.shape == (FRAME, FRAME, 3)
            for msg in ({"type": "view", "below": False}, {"type": "chromatic", "on": False},
                        {"type": "sun", "dir": [0, -1, 0]}):
                await a.send(msg)
                await a.json("state")
    run(go())


def test_pause_and_step(server):
    pool = server.viewer.pool

    async def go():
        async with Page(server.port) as page:
            await page.send({"type": "pause", "on": True})
            assert (await page.json("state"))["paused"]
            await asyncio.sleep(0.1)
            steps = pool.steps
            await asyncio.sleep(0.2)
            assert pool.steps == steps
            await page.send({"type": "step", "n": 3})
            await asyncio.sleep(0.2)
            assert pool.steps == steps + 3
            await page.send({"type": "pause", "on": False})
            await page.json("state")
            await asyncio.sleep(0.3)
            assert pool.steps > steps + 3
    run(go())


def test_save_png_and_exr_and_record_gif(server, tmp_path):
    async def go():
        async with Page(server.port) as page:
            await page.send({"type": "save", "format": "png"})
            f = await page.json("file")
            assert f["name"].endswith(".png") and f["mime"] == "image/png"
            with Image.open(io.BytesIO(base64.b64decode(f["data"]))) as im:
                assert im.size == (FRAME, FRAME)
            await page.send({"type": "save", "format": "exr"})
            f = await page.json("file")
            path = tmp_path / f["name"]
            path.write_bytes(base64.b64decode(f["data"]))
            exr = jc.read_image(path)
            assert exr.shape == (FRAME, FRAME, 3) and exr.dtype == np.float32
            await page.send({"type": "record", "frames": 4})
            assert (await page.json("record_started"))["frames"] == 4
            f = await page.json("file", timeout=30)
            with Image.open(io.BytesIO(base64.b64decode(f["data"]))) as im:
                assert im.format == "GIF" and im.n_frames == 4 and im.size == (FRAME, FRAME)
    run(go())


def test_fit_streams_progress_and_result(server):
    buf = io.BytesIO()
    Image.fromarray(np.tile(np.arange(40, dtype=np.uint8) * 6, (30, 1))).save(buf, "PNG")
    image = "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()

    async def go():
        async with Page(server.port) as page:
            await page.send({"type": "fit", "image": image, "mode": "freeform"})
            assert (await page.json("fit_started"))["mode"] == "freeform"
            p0, p1 = await page.json("fit_progress"), await page.json("fit_progress")
            assert (p0["loss"], p1["loss"]) == (0.5, 0.1)
            assert "image" not in p0  # the current caustic travels as it is
            np.testing.assert_array_equal(png_pixels(p1["image"]), np.round(fake_current() / 2 * 255))
            done = await page.json("fit_done")
            assert done["shape"] == [30, 30]  # the centred square of the 40×30 image
            assert done["history"] == [1.0, 0.5, 0.1] and done["n_drops"] == 3
    run(go())


def test_freeform_fit_streams_the_current_caustic_of_its_heights(monkeypatch):
    """The real fit panel (`run_fit`, tiny): each progress message's current caustic is the
    forward model (`inverse`'s floor caustics) at the surface the fit had reached then."""
    import functools

    import inverse.freeform as freeform
    from inverse import Optics
    from inverse.model import caustics
    from render.viewer.fitting import caustic_png, run_fit

    surfaces = []
    real = freeform._current

    def recording(*args):
        surface, image = real(*args)
        surfaces.append(surface)
        return surface, image

    monkeypatch.setattr(freeform, "_current", recording)
    # 100 iterations run as two chunks of 50: two previews
    fitter = functools.partial(run_fit, iterations=100, preview_seconds=0.0)
    viewer = Viewer(TopDownRenderer(32), Pool(16), port=0, fitter=fitter, fit_resolution=8, warm_up=False)
    target = np.zeros((8, 8))
    target[2:5, 3:7] = 1.0
    image = "data:image/png;base64," + caustic_png(target * 2)

    async def go(port):
        async with Page(port) as page:
            await page.send({"type": "fit", "image": image, "mode": "freeform"})
            await page.json("fit_started")
            shown = [(await page.json("fit_progress", timeout=60))["image"] for _ in range(2)]
            done = await page.json("fit_done", timeout=60)
            return shown, done

    with ServerThread(viewer) as s:
        shown, done = run(go(s.port))
    assert len(surfaces) == 2 and not np.allclose(surfaces[0], surfaces[1])
    for png, h in zip(shown, surfaces):
        forward = np.asarray(caustics(jnp.asarray(h), Optics(), 8))
        np.testing.assert_array_equal(png_pixels(png), png_pixels(caustic_png(forward)))
    assert png_pixels(shown[0]).std() > 0  # not a blank picture
    assert done["image"] == shown[-1]


def test_drop_fit_previews_are_the_forward_model_at_the_callbacks_drops(monkeypatch):
    """A drop fit whose callback gives its current drops (`theta`), not an image: the
    preview is `inverse.render_drops` there; previews are throttled, the last one comes."""
    import inverse
    from render.viewer import fitting

    thetas = [np.array([[0.1, -0.2, 0.3, 0.02]]), np.array([[0.2, -0.1, 0.25, 0.03]])]

    class Fit:
        theta, loss, history = thetas[-1], 0.1, np.array([1.0, 0.1])
        image = target = np.ones((8, 8))

    def fake_fit_drops(target, n_drops, *, steps, resolution, size, callback):
        for k, theta in enumerate(thetas):
            callback({"stage": k, "losses": [0.5 / (k + 1), 0.7], "seconds": 0.0, "theta": theta})
        return Fit()

    monkeypatch.setattr(inverse, "fit_drops", fake_fit_drops)
    sent = []
    fitting.run_fit(np.ones((8, 8)), mode="drops", n_drops=1, steps=4, resolution=8, progress=sent.append)
    assert [m["loss"] for m in sent] == [0.5, 0.25]
    forward = np.asarray(inverse.render_drops(thetas[0], 8, 4, None, inverse.Optics(), 8))
    np.testing.assert_array_equal(png_pixels(sent[0]["image"]), png_pixels(fitting.caustic_png(forward)))
    assert png_pixels(sent[0]["image"]).std() > 0
    assert "image" not in sent[1]  # within PREVIEW_SECONDS of the first


def test_port_in_use_is_a_clear_error_and_stop_releases_the_port():
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    port = sock.getsockname()[1]

    async def go():
        viewer = Viewer(TopDownRenderer(32), Pool(16), port=port, warm_up=False)
        with pytest.raises(ViewerError, match=f"127.0.0.1:{port}: the port is already in use"):
            await viewer.start()
        sock.close()
        viewer = Viewer(TopDownRenderer(32), Pool(16), port=port, warm_up=False)
        assert await viewer.start() == port
        await viewer.stop()
        again = socket.socket()
        again.bind(("127.0.0.1", port))  # released
        again.close()
    run(go())


def test_cli_port_in_use_prints_one_line():
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    port = sock.getsockname()[1]
    try:
        p = subprocess.run([sys.executable, "-m", "render.viewer.cli", "view", "--no-browser",
                            "--size", "16", "--frame-size", "32", "--port", str(port),
                          "--renderer", "topdown"],
                           capture_output=True, text=True, timeout=120)
    finally:
        sock.close()
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "already in use" in lines[0] and lines[0].startswith("jaxcaustics view: error:")


def test_cli_serves_until_sigterm_and_releases_the_port():
    import signal

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    p = subprocess.Popen([sys.executable, "-m", "render.viewer.cli", "view", "--no-browser",
                          "--size", "16", "--frame-size", "32", "--port", str(port),
                          "--renderer", "topdown"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline()
        assert f"127.0.0.1:{port}" in line
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    assert "stopped" in out
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
