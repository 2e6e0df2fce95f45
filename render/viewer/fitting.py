"""The viewer's fit panel: `inverse.fit_drops` / `inverse.fit_heightfield` on a dropped image."""

from __future__ import annotations

from typing import Callable

import numpy as np

from .frames import png_base64


def caustic_png(image: np.ndarray) -> str:
    """A relative-irradiance map (mean 1) as the page shows it: `[0, 2]` → black..white."""
    return png_base64(np.asarray(image, np.float64) / 2.0)


def run_fit(target: np.ndarray, *, mode: str, n_drops: int = 3, steps: int = 20,
            resolution: int = 32, progress: Callable[[dict], None] = lambda info: None) -> dict:
    """Fit `target` (`(H, H)` luminance) and return the page's `fit_done` fields.

    `mode`: `"drops"` (`inverse.fit_drops` with `n_drops` drops and `steps` water updates) or
    `"freeform"` (`inverse.fit_heightfield`). `progress(info)` receives, after each stage of
    the fit, `{"stage", "loss", "seconds"}` (and `"image"`, a base64 PNG, where the fit's
    callback offers the current caustic as `info["image"]`).
    """
    import inverse

    def callback(info: dict) -> None:
        loss = info.get("loss")
        if loss is None and info.get("losses"):
            loss = float(np.nanmin(np.asarray(info["losses"], np.float64)))
        msg = {"stage": int(info.get("stage", 0)), "loss": float(loss) if loss is not None else None,
               "seconds": float(info.get("seconds", 0.0))}
        if "image" in info:
            msg["image"] = caustic_png(info["image"])
        progress(msg)

    if mode == "drops":
        fit = inverse.fit_drops(target, n_drops, steps=steps, resolution=resolution,
                                size=resolution, callback=callback)
        extra = {"drops": np.asarray(fit.theta).tolist()}
    elif mode == "freeform":
        fit = inverse.fit_heightfield(target, resolution=resolution, callback=callback)
        extra = {}
    else:
        raise ValueError(f"fit mode must be 'drops' or 'freeform', got {mode!r}")
    history = np.asarray(fit.history, np.float64)
    return {"mode": mode, "loss": float(fit.loss),
            "history": [float(v) for v in history[np.isfinite(history)]],
            "image": caustic_png(fit.image), "target": caustic_png(fit.target), **extra}
