"""Helpers for the viewer tests: a server in a background thread, WebSocket clients."""

from __future__ import annotations

import asyncio
import io
import json
import threading
import time

import aiohttp
import numpy as np
from PIL import Image


class ServerThread:
    """Run a `render.viewer.server.Viewer` in its own event loop on a daemon thread."""

    def __init__(self, viewer):
        self.viewer = viewer
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, daemon=True)

    def __enter__(self):
        self._thread.start()
        self.port = asyncio.run_coroutine_threadsafe(self.viewer.start(), self.loop).result(120)
        self.url = f"http://127.0.0.1:{self.port}/"
        return self

    def __exit__(self, *exc):
        asyncio.run_coroutine_threadsafe(self.viewer.stop(), self.loop).result(30)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(10)
        self.loop.close()


class Page:
    """A WebSocket client speaking the page's protocol (use inside `async with`)."""

    def __init__(self, port: int):
        self.url = f"http://127.0.0.1:{port}/ws"
        self.pending_meta = None

    async def __aenter__(self):
        self.session = aiohttp.ClientSession()
        self.ws = await self.session.ws_connect(self.url, max_msg_size=32 * 2**20)
        self.hello = await self.json("hello")
        return self

    async def __aexit__(self, *exc):
        await self.ws.close()
        await self.session.close()

    async def send(self, obj) -> None:
        await self.ws.send_str(obj if isinstance(obj, str) else json.dumps(obj))

    async def next(self, timeout: float = 10.0):
        """The next message: a dict (JSON) or `(meta, image)` for a frame."""
        while True:
            msg = await self.ws.receive(timeout=timeout)
            if msg.type == aiohttp.WSMsgType.TEXT:
                obj = json.loads(msg.data)
                if obj["type"] == "frame":
                    self.pending_meta = obj
                    continue
                return obj
            if msg.type == aiohttp.WSMsgType.BINARY:
                meta, self.pending_meta = self.pending_meta, None
                return meta, msg.data
            raise ConnectionError(f"socket ended: {msg.type}")

    async def json(self, kind: str, timeout: float = 10.0) -> dict:
        """Skip frames (acking them) until a JSON message of type `kind`."""
        deadline = time.monotonic() + timeout
        while True:
            m = await self.next(max(0.01, deadline - time.monotonic()))
            if isinstance(m, tuple):
                await self.send({"type": "ack", "seq": m[0]["seq"]})
                continue
            if m["type"] == kind:
                return m

    async def frame(self, timeout: float = 10.0, ack: bool = True):
        """The next frame `(meta, pixels uint8 (H, W, 3))`, acked unless `ack=False`."""
        deadline = time.monotonic() + timeout
        while True:
            m = await self.next(max(0.01, deadline - time.monotonic()))
            if isinstance(m, tuple):
                meta, data = m
                if ack:
                    await self.send({"type": "ack", "seq": meta["seq"]})
                return meta, decode(data)


def decode(data: bytes) -> np.ndarray:
    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB"))


def rss_bytes() -> int:
    """This process's resident set size (Linux `/proc`)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise OSError("no VmRSS in /proc/self/status")


def fake_fitter(target, *, mode, n_drops, steps, resolution, progress, pause=0.0):
    """Stands in for `render.viewer.fitting.run_fit` (a real fit compiles for minutes on
    CPU): the same messages, two progress stages (the second with a current caustic, a
    horizontal ramp) and, `pause` seconds later, a result."""
    from render.viewer.fitting import caustic_png

    progress({"stage": 0, "loss": 0.5, "seconds": 0.01})
    progress({"stage": 1, "loss": 0.1, "seconds": 0.01, "image": caustic_png(fake_current())})
    time.sleep(pause)
    return {"mode": mode, "loss": 0.1, "history": [1.0, 0.5, 0.1],
            "image": caustic_png(np.ones((8, 8))), "target": caustic_png(target),
            "shape": list(target.shape), "n_drops": n_drops}


def fake_current() -> np.ndarray:
    """The stand-in fit's current caustic: `(8, 8)`, a ramp from 0 to 2 along x."""
    return np.tile(np.linspace(0.0, 2.0, 8), (8, 1))


def png_pixels(data: str) -> np.ndarray:
    """A base64 PNG (as the fit messages carry) as an array (grey: `(H, W)`)."""
    import base64

    with Image.open(io.BytesIO(base64.b64decode(data))) as im:
        return np.asarray(im)
