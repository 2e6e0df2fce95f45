"""The viewer in a real browser: headless Chromium (the distribution's) driven by Playwright.

Opens the page, waits for frames, clicks the water, checks that the frames change around the
clicked point (and not far from it), and takes a screenshot of the page (kept where
`JAXCAUSTICS_VIEWER_SCREENSHOT` says, e.g. `docs/viewer.png` for the README).
"""

from __future__ import annotations

import functools
import io
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("aiohttp")

from render.viewer import TopDownRenderer  # noqa: E402
from render.viewer.pool import Pool  # noqa: E402
from render.viewer.server import Viewer  # noqa: E402
from viewer_support import ServerThread, fake_current, fake_fitter  # noqa: E402

#: Where the screenshot is kept (`None`: the test's temporary folder, so that a test run never
#: touches the tracked `docs/viewer.png`).
SCREENSHOT = os.environ.get("JAXCAUSTICS_VIEWER_SCREENSHOT")
FRAME = 256


def _browser() -> str | None:
    for name in (os.environ.get("CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        path = name and shutil.which(name)
        if path:
            return path
    return None


def _crop(png: bytes) -> np.ndarray:
    with Image.open(io.BytesIO(png)) as im:
        return np.asarray(im.convert("RGB"), np.float64)


def test_page_in_chromium_click_makes_waves(tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    executable = _browser()
    if executable is None:
        pytest.skip("no Chromium executable found (apt-get install chromium; or set CHROMIUM)")
    # The stand-in fit pauses after its current-caustic preview, so the page shows it mid-fit.
    viewer = Viewer(TopDownRenderer(FRAME), Pool(64), port=0, fitter=functools.partial(fake_fitter, pause=3.0))
    with ServerThread(viewer) as server, sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=executable, args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1100, "height": 900})
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(server.url)
            page.wait_for_function("window.viewer && window.viewer.frames >= 3", timeout=30000)
            canvas = page.locator("#view")
            box = canvas.bounding_box()
            scale = page.evaluate("window.devicePixelRatio")  # screenshot pixels per CSS pixel

            # Pause (the page's checkbox), so that only the drop changes the frames.
            page.click("#pause")
            page.wait_for_function("document.getElementById('pause').checked")
            time.sleep(0.3)
            frames = page.evaluate("window.viewer.frames")
            page.wait_for_function(f"window.viewer.frames >= {frames}", timeout=5000)
            before = _crop(canvas.screenshot())
            # Click the water at 70 % across, 30 % down.
            cx, cy = 0.7 * box["width"], 0.3 * box["height"]
            frames = page.evaluate("window.viewer.frames")
            canvas.click(position={"x": cx, "y": cy})
            page.wait_for_function("window.viewer.drops.length >= 1", timeout=10000)
            page.wait_for_function(f"window.viewer.frames >= {frames + 1}", timeout=20000)
            time.sleep(0.2)
            drop = page.evaluate("window.viewer.drops[0]")
            expected = viewer.renderer.unproject(cx * FRAME / box["width"], cy * FRAME / box["height"])
            assert (drop["x"], drop["z"]) == pytest.approx(expected, abs=0.01)
            after = _crop(canvas.screenshot())

            diff = np.abs(after - before).max(axis=2)
            sb = page.locator("#stats").bounding_box()  # the fps overlay changes by itself
            x0, y0 = int((sb["x"] - box["x"]) * scale), int((sb["y"] - box["y"]) * scale)
            diff[max(0, y0):y0 + int(sb["height"] * scale) + 2, max(0, x0):x0 + int(sb["width"] * scale) + 2] = 0
            r = int(0.12 * before.shape[1])
            px, py = int(cx * scale), int(cy * scale)
            near = diff[py - r:py + r, px - r:px + r]
            qx, qy = int(0.25 * before.shape[1]), int(0.75 * before.shape[0])  # far corner
            far = diff[qy - r:qy + r, qx - r:qx + r]
            assert near.max() > 40 and (near > 8).mean() > 0.02, \
                f"no change around the click (max |Δ| {near.max():.0f}, {(near > 8).mean():.1%} changed)"
            assert far.max() <= 8, f"frames changed far from the click (max |Δ| {far.max():.0f})"
            # The rings are centred on the drop: the mean of the changed pixels in the window
            # around the click (the whole frame's would lean away from the pool's edge, which
            # cuts the rings) lies at the click.
            changed = np.argwhere(near > 8) + [py - r, px - r]
            centre = changed.mean(axis=0)
            assert np.hypot(centre[1] - px, centre[0] - py) < 0.05 * before.shape[1]

            # Running again, the waves spread.
            page.click("#pause")
            frames = page.evaluate("window.viewer.frames")
            page.wait_for_function(f"window.viewer.frames >= {frames + 10}", timeout=20000)
            stats = page.locator("#stats").inner_text()
            assert "fps" in stats and "caustics" in stats
            for fx, fy in [(0.3, 0.35), (0.55, 0.7), (0.42, 0.52)]:
                canvas.click(position={"x": fx * box["width"], "y": fy * box["height"]})
                time.sleep(0.25)
            page.wait_for_function(f"window.viewer.frames >= {frames + 30}", timeout=20000)
            shot = Path(SCREENSHOT) if SCREENSHOT else tmp_path / "viewer.png"
            shot.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(shot))  # for the README, before the stand-in fit
            assert shot.stat().st_size > 10000

            # Save frame: the browser downloads the PNG the server sends.
            with page.expect_download() as download:
                page.click("#save-png")
            assert download.value.suggested_filename.endswith(".png")
            saved = tmp_path / "frame.png"
            download.value.save_as(saved)
            with Image.open(saved) as im:
                assert im.size == (FRAME, FRAME)

            # Fit panel: choose a target, run the (stand-in) fit, see result and loss curve.
            target = tmp_path / "target.png"
            Image.fromarray((np.indices((32, 32)).sum(0) * 4).astype(np.uint8)).save(target)
            page.set_input_files("#fit-file", str(target))
            page.wait_for_function("!document.getElementById('fit-start').disabled")
            page.click("#fit-start")
            # Mid-fit: the current caustic (the stand-in's ramp, dark left, bright right)
            # appears beside the target while the fit still runs.
            page.wait_for_function("document.getElementById('fit-current').naturalWidth === 8", timeout=30000)
            assert not page.text_content("#fit-status").startswith("done")
            assert page.get_attribute("#fit-target", "src").startswith("data:")
            ramp = page.evaluate("""() => { const im = document.getElementById('fit-current');
                const c = document.createElement('canvas'); c.width = 8; c.height = 8;
                const g = c.getContext('2d'); g.drawImage(im, 0, 0);
                const d = g.getImageData(0, 0, 8, 8).data; const row = [];
                for (let j = 0; j < 8; j++) row.push(d[4 * (3 * 8 + j)]); return row; }""")
            np.testing.assert_allclose(ramp, np.round(fake_current()[3] / 2 * 255), atol=1)
            page.wait_for_function("document.getElementById('fit-status').textContent.startsWith('done')",
                                   timeout=30000)
            assert page.get_attribute("#fit-current", "src").startswith("data:image/png;base64,")
            curve = page.evaluate("""() => { const c = document.getElementById('loss');
                const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
                let n = 0; for (let i = 3; i < d.length; i += 4) n += d[i] > 0; return n; }""")
            assert curve > 100, "no loss curve drawn"
            assert not errors, errors
        finally:
            browser.close()
