"""The viewer's fit panel: `inverse.fit_drops` / `inverse.fit_heightfield` on a dropped image,
with the current caustic streamed beside the target while the fit runs.

Only public `inverse` functions are used. The current caustic of a drop fit is the one its
callback offers (`info["image"]`), else the forward model `inverse.render_drops` at the
callback's current drops (`info["theta"]`); that of a freeform fit is rendered on demand by
`inverse.fit_heightfield`'s progress callback (`info["current"]()`) after a chunk of its
iterations.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from .frames import png_base64

PREVIEW_SECONDS = 0.5
"""Least time from one current-caustic preview of a fit to the next."""


def caustic_png(image: np.ndarray) -> str:
    """A relative-irradiance map (mean 1) as the page shows it: `[0, 2]` → black..white."""
    return png_base64(np.asarray(image, np.float64) / 2.0)


class _Throttle:
    """`ready()` is true when `seconds` have passed since the last `sent()` (or `force`)."""

    def __init__(self, seconds: float):
        self.seconds, self.last = float(seconds), -np.inf

    def ready(self, force: bool = False) -> bool:
        return force or time.monotonic() - self.last >= self.seconds

    def sent(self) -> None:
        self.last = time.monotonic()


def run_fit(target: np.ndarray, *, mode: str, n_drops: int = 3, steps: int = 20,
            resolution: int = 32, progress: Callable[[dict], None] = lambda info: None,
            preview_seconds: float = PREVIEW_SECONDS, iterations: int = 200) -> dict:
    """Fit `target` (`(H, H)` luminance) and return the page's `fit_done` fields.

    `mode`: `"drops"` (`inverse.fit_drops` with `n_drops` drops and `steps` water updates) or
    `"freeform"` (`inverse.fit_heightfield` with its defaults, `iterations` per stage). `progress(info)` receives, as the fit goes,
    `{"stage", "loss", "seconds"}` and, once `preview_seconds` have passed since the last
    one (and after the freeform fit's last piece), `"image"`: the current caustic, a base64
    PNG (`caustic_png`) of the fit's forward model at its current parameters. The final
    caustic also comes in the result (`"image"`).
    """
    import inverse

    throttle = _Throttle(preview_seconds)
    started = time.perf_counter()
    if mode == "drops":
        def callback(info: dict) -> None:
            loss = info.get("loss")
            if loss is None and info.get("losses"):
                loss = float(np.nanmin(np.asarray(info["losses"], np.float64)))
            msg = {"stage": int(info.get("stage", 0)), "loss": float(loss) if loss is not None else None,
                   "seconds": float(info.get("seconds", 0.0))}
            if ("image" in info or "theta" in info) and throttle.ready():
                image = info.get("image")
                if image is None:
                    image = inverse.render_drops(np.asarray(info["theta"]), resolution, steps, None,
                                                 inverse.Optics(), resolution)
                msg["image"] = caustic_png(np.asarray(image))
                throttle.sent()
            progress(msg)

        fit = inverse.fit_drops(target, n_drops, steps=steps, resolution=resolution,
                                size=resolution, callback=callback)
        extra = {"drops": np.asarray(fit.theta).tolist()}
        history = np.asarray(fit.history, np.float64)
    elif mode == "freeform":
        fit = _freeform(inverse, target, resolution, iterations, progress, throttle, started)
        extra, history = {}, np.asarray(fit.history, np.float64)
    else:
        raise ValueError(f"fit mode must be 'drops' or 'freeform', got {mode!r}")
    return {"mode": mode, "loss": float(fit.loss),
            "history": [float(v) for v in history[np.isfinite(history)]],
            "image": caustic_png(fit.image), "target": caustic_png(fit.target), **extra}


def _freeform(inverse, target, resolution: int, iterations: int, progress, throttle, started):
    """`inverse.fit_heightfield` with its defaults, `iterations` per stage; after each chunk
    of its iterations, once the throttle allows, the caustic reached so far (its progress
    callback's `current()`). Returns the fit."""

    def report(info: dict) -> None:
        msg = {"stage": int(info["stage"]), "loss": float(info["loss"]),
               "seconds": time.perf_counter() - started}
        if throttle.ready(force=info["done"] == info["total"]):
            msg["image"] = caustic_png(info["current"]()[1])
            throttle.sent()
        progress(msg)

    return inverse.fit_heightfield(target, resolution=resolution, iterations=iterations, progress=report)
