"""The viewer's server: the page, and a WebSocket `/ws` streaming frames of one shared pool.

One `Pool` steps the water at a fixed rate; a render thread renders the latest state whenever
a page is ready for a frame and the water (or the view) has changed. Each page has at most one
frame in flight: it acks every frame (`{"type": "ack", "seq": n}`), and only then gets the
newest one — frames are never queued, so none goes out stale. The message protocol is in
the `render.viewer` docstring (and `messages.py` for the checks).
"""

from __future__ import annotations

import asyncio
import base64
import dataclasses
import errno
import json
import threading
import time
from pathlib import Path
from typing import Callable
from urllib.parse import urlsplit

import numpy as np
from aiohttp import WSMsgType, web

from . import frames as _frames
from .messages import MessageError, parse
from .pool import Pool
from .renderer import Renderer, make_renderer

STATIC = Path(__file__).parent / "static"
RECORD_FPS = 20.0


class ViewerError(RuntimeError):
    """The server cannot start (for example: the port is in use); the text is one line."""


@dataclasses.dataclass
class Frame:
    seq: int
    key: tuple
    jpeg: bytes
    t: float  # wall-clock time (time.time()) of the water snapshot it shows
    step: int
    timings: dict


@dataclasses.dataclass(eq=False)
class _Client:
    ws: web.WebSocketResponse
    ready: bool = False
    last_seq: int = -1
    lock: asyncio.Lock = dataclasses.field(default_factory=asyncio.Lock)

    async def send_json(self, obj) -> None:
        async with self.lock:
            if not self.ws.closed:
                await self.ws.send_str(json.dumps(obj))


class Viewer:
    """The viewer server (`start`/`stop` inside an event loop; `serve` runs one to the end).

    - `renderer`: a `render.viewer.Renderer` (default `make_renderer("auto", frame_size)`).
    - `pool`: a `Pool` (default `Pool(size, rate=rate)`).
    - `host`, `port`: where to listen (`port=0`: any free port; see `port` after `start`).
    - `quality`: JPEG quality of the stream; `max_fps`: render at most this often.
    - `fit_resolution`: resolution the fit panel fits at; `fitter`: the fit function
      (default `fitting.run_fit`, same signature).
    - `exit_on_close`: stop the server once the last page closes (after `grace` seconds).
    - `warm_up`: at `start`, compile the views the settings can switch to (the renderer's
      optional `warm_up`), so that a toggle never stalls the stream.
    """

    def __init__(self, renderer: Renderer | None = None, pool: Pool | None = None, *,
                 size: int = 128, frame_size: int = 512, host: str = "127.0.0.1",
                 port: int = 8765, rate: float = 60.0, quality: int = 85, max_fps: float = 60.0,
                 fit_resolution: int = 32, fitter: Callable | None = None,
                 exit_on_close: bool = False, grace: float = 3.0, warm_up: bool = True):
        self.renderer = renderer if renderer is not None else make_renderer("auto", frame_size)
        if not isinstance(self.renderer, Renderer):
            raise TypeError("renderer must implement render.viewer.Renderer")
        self.pool = pool if pool is not None else Pool(size, rate=rate)
        self.host, self.port = host, int(port)
        self.quality, self.max_fps = int(quality), float(max_fps)
        self.fit_resolution = int(fit_resolution)
        if fitter is None:
            from .fitting import run_fit as fitter
        self.fitter = fitter
        self.exit_on_close, self.grace = exit_on_close, float(grace)
        self.warm_up = bool(warm_up)
        self.on_exit: Callable[[], None] | None = None
        self.view = {"below": False, "chromatic": False, "sun": [0.0, -1.0, 0.0]}
        self.render_fps = 0.0
        self._view_version = 0
        self._clients: set[_Client] = set()
        self._latest: Frame | None = None
        self._seq = 0
        self._render_lock = threading.Lock()
        self._wake = threading.Event()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._runner: web.AppRunner | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._busy = {"fit": False, "record": False}
        self._ever_connected = False

    # -- lifecycle -------------------------------------------------------------------------
    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    async def start(self) -> int:
        """Listen, start the simulation and render threads; return the bound port.

        **Raises:** `ViewerError` with a one-line reason if the address cannot be bound.
        """
        self._loop = asyncio.get_running_loop()
        app = web.Application(client_max_size=16 * 2**20)
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._websocket)
        app.router.add_static("/static/", STATIC)
        self._runner = web.AppRunner(app, handle_signals=False, access_log=None)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        try:
            await site.start()
        except OSError as e:
            await self._runner.cleanup()
            self._runner = None
            if e.errno == errno.EADDRINUSE:
                raise ViewerError(
                    f"cannot listen on {self.host}:{self.port}: the port is already in use "
                    "(stop the other server, or pick another with --port; --port 0 takes any free one)"
                ) from None
            raise ViewerError(f"cannot listen on {self.host}:{self.port}: {e.strerror or e}") from None
        self.port = self._runner.addresses[0][1]
        await asyncio.to_thread(self._render_now)  # compile the renderer before the first page
        warm_up = getattr(self.renderer, "warm_up", None)
        if self.warm_up and warm_up is not None:
            # Compile the other views now: compiling while streaming would stall the frames.
            await asyncio.to_thread(warm_up, self.pool.size)
        self._closing.clear()
        self.pool.start()
        self._thread = threading.Thread(target=self._render_loop, name="jaxcaustics-render",
                                        daemon=True)
        self._thread.start()
        return self.port

    async def stop(self) -> None:
        """Close every page's socket, stop the threads, release the port."""
        self._closing.set()
        self._wake.set()
        for c in list(self._clients):
            await c.ws.close(code=1001, message=b"server stopping")
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None
        self.pool.stop()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 5)
            self._thread = None

    # -- HTTP ------------------------------------------------------------------------------
    async def _index(self, request):
        return web.FileResponse(STATIC / "index.html")

    async def _websocket(self, request):
        origin = request.headers.get("Origin")
        if origin is not None and urlsplit(origin).netloc != request.host:
            # Another site's page in the user's browser must not drive the pool.
            raise web.HTTPForbidden(text=f"WebSocket from origin {origin!r} refused")
        ws = web.WebSocketResponse(heartbeat=30.0, max_msg_size=16 * 2**20)
        await ws.prepare(request)
        client = _Client(ws)
        self._clients.add(client)
        self._ever_connected = True
        w, h = self.renderer.size
        from .messages import TYPES
        await client.send_json({"type": "hello", "width": w, "height": h,
                                "renderer": getattr(self.renderer, "name", type(self.renderer).__name__),
                                "rate": self.pool.rate, "water": self.pool.size, "types": list(TYPES),
                                **self._state()})
        self._ready(client)
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    await self._handle(client, msg.data)
                elif msg.type == WSMsgType.BINARY:
                    await client.send_json({"type": "error", "message": "send JSON text, not binary"})
        finally:
            self._clients.discard(client)
            if self.exit_on_close and not self._clients and not self._closing.is_set():
                self._loop.call_later(self.grace, self._exit_if_empty)
        return ws

    def _exit_if_empty(self) -> None:
        if not self._clients and self.on_exit is not None:
            self.on_exit()

    # -- frames ----------------------------------------------------------------------------
    def _key(self):
        return (self.pool.version, self._view_version)

    def _ready(self, client: _Client) -> None:
        """`client` can take a frame: send the latest if it is current, else ask for one."""
        client.ready = True
        f = self._latest
        if f is not None and f.seq > client.last_seq and (
                f.key == self._key() or time.time() - f.t < 0.05):
            self._send_frame(client, f)
        else:
            self._wake.set()

    def _send_frame(self, client: _Client, frame: Frame) -> None:
        client.ready = False
        client.last_seq = frame.seq
        asyncio.ensure_future(self._send_frame_async(client, frame))

    async def _send_frame_async(self, client: _Client, frame: Frame) -> None:
        meta = {"type": "frame", "seq": frame.seq, "step": frame.step, "t": frame.t,
                "age_ms": 1e3 * (time.time() - frame.t), "timings": frame.timings,
                "render_fps": self.render_fps, "sim_rate": self.pool.measured_rate,
                "clients": len(self._clients)}
        try:
            async with client.lock:
                if client.ws.closed:
                    return
                await client.ws.send_str(json.dumps(meta))
                await client.ws.send_bytes(frame.jpeg)
        except (ConnectionError, RuntimeError):
            self._clients.discard(client)

    def _publish(self, frame: Frame) -> None:
        self._latest = frame
        for c in list(self._clients):
            if c.ready and c.last_seq < frame.seq:
                self._send_frame(c, frame)

    def _render_now(self):
        """Render the current water: `(rgb, timings, state steps, snapshot time, key)`."""
        key = self._key()
        state, _, steps = self.pool.snapshot()
        t = time.time()
        with self._render_lock:
            rgb, timings = self.renderer.render(state)
        return rgb, dict(timings), steps, t, key

    def _render_loop(self) -> None:
        last_key, t_prev = None, time.perf_counter()
        while not self._closing.is_set():
            wanted = any(c.ready for c in list(self._clients))
            if not wanted or self._key() == last_key:
                self._wake.wait(0.02 if wanted else 0.2)
                self._wake.clear()
                continue
            started = time.perf_counter()
            try:
                rgb, timings, steps, t, key = self._render_now()
                t0 = time.perf_counter()
                data = _frames.jpeg(_frames.to_uint8(rgb), self.quality)
                timings["encode"] = 1e3 * (time.perf_counter() - t0)
            except Exception as e:  # keep serving; tell the pages once per failure
                self._call(self._broadcast, {"type": "error", "message": f"render failed: {e}"})
                self._closing.wait(1.0)
                continue
            self._seq += 1
            last_key = key
            frame = Frame(self._seq, key, data, t, steps,
                          {k: round(float(v), 3) for k, v in timings.items()})
            self._call(self._publish, frame)
            now = time.perf_counter()
            self.render_fps = 0.9 * self.render_fps + 0.1 / max(now - t_prev, 1e-6)
            t_prev = now
            self._closing.wait(max(0.0, 1.0 / self.max_fps - (now - started)))

    def _call(self, fn, *args) -> None:
        if self._loop is not None and not self._loop.is_closed():
            try:
                self._loop.call_soon_threadsafe(fn, *args)
            except RuntimeError:  # loop closing
                pass

    def _broadcast(self, obj) -> None:
        for c in list(self._clients):
            asyncio.ensure_future(c.send_json(obj))

    def _state(self) -> dict:
        return {"paused": self.pool.paused, **self.view}

    def _view_changed(self, announce: bool = True) -> None:
        self._view_version += 1
        self._wake.set()
        if announce:
            self._broadcast({"type": "state", **self._state()})

    # -- messages --------------------------------------------------------------------------
    async def _handle(self, client: _Client, text: str) -> None:
        try:
            msg = parse(text, self.renderer.size)
            reply = await self._apply(client, msg)
        except (MessageError, ValueError, TypeError) as e:
            reply = {"type": "error", "message": str(e)}
        except Exception as e:  # the page learns of it; the server carries on
            reply = {"type": "error", "message": f"internal error: {type(e).__name__}: {e}"}
        if reply is not None:
            await client.send_json(reply)

    async def _apply(self, client: _Client, msg: dict):
        kind = msg["type"]
        if kind == "ack":
            if msg["seq"] == client.last_seq:
                self._ready(client)
            return None
        if kind == "click":
            with self._render_lock:
                hit = self.renderer.unproject(msg["x_px"], msg["y_px"])
            if hit is None:
                raise MessageError(f"click: pixel ({msg['x_px']:g}, {msg['y_px']:g}) misses the water")
            x, z = hit
            self.pool.drop(x, z, msg["radius"], msg["strength"])
            self._wake.set()
            return {"type": "drop", "x": x, "z": z, "radius": msg["radius"],
                    "strength": msg["strength"]}
        if kind == "orbit":
            with self._render_lock:
                self.renderer.orbit(msg["dyaw"], msg["dpitch"])
            self._view_changed(announce=False)  # frequent while dragging; frames show it
            return None
        if kind == "view":
            with self._render_lock:
                self.renderer.set_view(msg["below"])
            self.view["below"] = msg["below"]
            self._view_changed()
            return None
        if kind == "sun":
            with self._render_lock:
                self.renderer.set_sun(msg["dir"])  # ValueError → error reply, old sun kept
            self.view["sun"] = msg["dir"]
            self._view_changed()
            return None
        if kind == "chromatic":
            with self._render_lock:
                self.renderer.set_chromatic(msg["on"])
            self.view["chromatic"] = msg["on"]
            self._view_changed()
            return None
        if kind == "pause":
            self.pool.paused = msg["on"]
            self._broadcast({"type": "state", **self._state()})
            return None
        if kind == "step":
            await asyncio.to_thread(self.pool.advance, msg["n"])
            self._wake.set()
            return None
        if kind == "reset":
            self.pool.reset()
            self._wake.set()
            return None
        if kind == "save":
            rgb, _, steps, _, _ = await asyncio.to_thread(self._render_now)
            data = await asyncio.to_thread(_frames.saved_frame, rgb, msg["format"])
            mime = {"png": "image/png", "exr": "image/x-exr"}[msg["format"]]
            return _file(f"jaxcaustics_{steps:06d}.{msg['format']}", mime, data)
        if kind == "record":
            self._claim("record")
            asyncio.ensure_future(self._record(client, msg["frames"]))
            return {"type": "record_started", "frames": msg["frames"]}
        if kind == "fit":
            target = _frames.decode_target(msg["image"])  # ValueError → error reply
            self._claim("fit")
            asyncio.ensure_future(self._fit(client, target, msg))
            return {"type": "fit_started", "mode": msg["mode"]}
        raise MessageError(f"unhandled message type {kind!r}")  # pragma: no cover

    def _claim(self, job: str) -> None:
        if self._busy[job]:
            raise MessageError(f"{job}: one is already running")
        self._busy[job] = True

    async def _record(self, client: _Client, count: int) -> None:
        try:
            pixels, durations = await asyncio.to_thread(self._record_frames, client, count)
            data = await asyncio.to_thread(_frames.gif, pixels, durations)
            await client.send_json(_file(f"jaxcaustics_{count}frames.gif", "image/gif", data))
        except Exception as e:
            await client.send_json({"type": "error", "message": f"record failed: {e}"})
        finally:
            self._busy["record"] = False

    def _record_frames(self, client: _Client, count: int):
        pixels, times = [], []
        period = 1.0 / RECORD_FPS
        due = time.perf_counter()
        for k in range(count):
            if self._closing.is_set():
                break
            rgb, *_ = self._render_now()
            pixels.append(_frames.to_uint8(rgb))
            times.append(time.perf_counter())
            if (k + 1) % 10 == 0 or k + 1 == count:
                self._call(self._progress, client, {"type": "record_progress", "done": k + 1,
                                                    "total": count})
            due += period
            self._closing.wait(max(0.0, due - time.perf_counter()))
        durations = list(np.diff(times) * 1e3) + [period * 1e3] if times else []
        return pixels, durations

    def _progress(self, client: _Client, obj) -> None:
        asyncio.ensure_future(client.send_json(obj))

    async def _fit(self, client: _Client, target: np.ndarray, msg: dict) -> None:
        def progress(info: dict) -> None:
            self._call(self._progress, client, {"type": "fit_progress", **info})

        try:
            result = await asyncio.to_thread(
                self.fitter, target, mode=msg["mode"], n_drops=msg["n_drops"], steps=msg["steps"],
                resolution=self.fit_resolution, progress=progress)
            await client.send_json({"type": "fit_done", **result})
        except Exception as e:
            await client.send_json({"type": "error", "message": f"fit failed: {e}"})
        finally:
            self._busy["fit"] = False


def _file(name: str, mime: str, data: bytes) -> dict:
    return {"type": "file", "name": name, "mime": mime,
            "data": base64.b64encode(data).decode("ascii")}


def serve(viewer: Viewer, *, open_browser: bool = False, log: Callable[[str], None] = print) -> None:
    """Run `viewer` until Ctrl-C / SIGTERM (or the last page closes, with `exit_on_close`).

    **Raises:** `ViewerError` if it cannot listen.
    """
    import signal

    async def main():
        await viewer.start()
        done = asyncio.Event()
        loop = asyncio.get_running_loop()
        viewer.on_exit = done.set
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, done.set)
            except (NotImplementedError, RuntimeError):  # not the main thread / platform
                pass
        log(f"jaxcaustics view: serving {viewer.url} (Ctrl-C stops)")
        if open_browser:
            import webbrowser

            await asyncio.to_thread(webbrowser.open, viewer.url)
        try:
            await done.wait()
        finally:
            await viewer.stop()
            log("jaxcaustics view: stopped")

    asyncio.run(main())
