"""Bounded load test on 127.0.0.1: several pages acking frames at once.

`JAXCAUSTICS_VIEWER_LOAD_SECONDS=20 pytest tests/test_viewer_load.py` runs the issue's 20 s
version; the suite's default is 5 s.
"""

from __future__ import annotations

import asyncio
import gc
import os
import random
import time

import pytest

pytest.importorskip("aiohttp")

from render.viewer import TopDownRenderer  # noqa: E402
from render.viewer.pool import Pool  # noqa: E402
from render.viewer.server import Viewer  # noqa: E402
from viewer_support import Page, ServerThread, rss_bytes  # noqa: E402

SECONDS = float(os.environ.get("JAXCAUSTICS_VIEWER_LOAD_SECONDS", "5"))
PAGES = 4
MAX_AGE = 0.5  # s, oldest frame any page may receive
MAX_RSS_GROWTH = 40 * 2**20  # bytes, from the end of the warm-up to the end


async def _page(port: int, until: float, warm: float, seed: int) -> dict:
    rng = random.Random(seed)
    ages, count = [], 0
    async with Page(port) as page:
        w, h = page.hello["width"], page.hello["height"]
        while time.time() < until:
            meta, _ = await page.frame(timeout=5.0, ack=False)
            age = time.time() - meta["t"]
            if time.time() > warm:
                ages.append(age)
                count += 1
            if rng.random() < 0.1:  # now and then a drop, as a user would
                await page.send({"type": "click", "x_px": rng.uniform(0.2, 0.8) * w,
                                 "y_px": rng.uniform(0.2, 0.8) * h, "strength": 0.03,
                                 "radius": 0.1})
            await page.send({"type": "ack", "seq": meta["seq"]})
    return {"ages": ages, "frames": count}


@pytest.mark.alone
def test_four_pages_get_fresh_frames_and_memory_stays_flat():
    renderer = TopDownRenderer(128)
    renderer.warm_up(48)  # compiled before the clock starts (another test process may be compiling)
    # This worker holds what every earlier test left (GBs of JAX caches): a full collection of
    # it pauses every thread for a second or more (a viewer process has none of it). Freeze it.
    gc.collect()
    gc.freeze()
    try:
        _serve_and_measure(renderer)
    finally:
        gc.unfreeze()


def _serve_and_measure(renderer):
    viewer = Viewer(renderer, Pool(48), port=0)
    with ServerThread(viewer) as server:
        async def go():
            start = time.time()
            warm = start + 1.0
            tasks = [asyncio.create_task(_page(server.port, start + 1.0 + SECONDS, warm, k))
                     for k in range(PAGES)]
            await asyncio.sleep(1.0)
            gc.collect()
            rss0 = rss_bytes()
            results = await asyncio.gather(*tasks)
            gc.collect()
            return results, rss0, rss_bytes()

        results, rss0, rss1 = asyncio.run(go())
    ages = [a for r in results for a in r["ages"]]
    frames = [r["frames"] for r in results]
    print(f"\n{PAGES} pages × {SECONDS:g} s: frames per page {frames}, "
          f"max age {1e3 * max(ages):.0f} ms, median {1e3 * sorted(ages)[len(ages) // 2]:.0f} ms, "
          f"RSS {rss0 / 2**20:.0f} → {rss1 / 2**20:.0f} MiB")
    assert min(frames) >= 3 * SECONDS, f"too few frames per page: {frames}"
    assert max(ages) < MAX_AGE, f"a frame {max(ages):.3f} s old was delivered"
    assert rss1 - rss0 < MAX_RSS_GROWTH, f"RSS grew {(rss1 - rss0) / 2**20:.1f} MiB"
