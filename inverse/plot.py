"""Fit summaries with matplotlib: fitted caustic | target | loss curve.

matplotlib is imported only when a summary is drawn, through its object API (a `Figure` on
the Agg canvas): no `pyplot`, no backend switch, no global configuration changed. The panels
sit at fixed places on the fixed-size figure (no layout engine: constrained layout drew the
figure's text several times over, half of the ~1 s a drawing took).
"""

from __future__ import annotations

import numpy as np


def summary_figure(image, target, history, stage_ends=(), *, stage_labels=(),
                   ylabel: str = "loss"):
    """A matplotlib `Figure`: the fitted caustic and the target (one grey scale,
    `[0, max(target)]`), and the loss against the iteration (log scale, stage ends dashed,
    each stage shaded alternately and named by `stage_labels` when given: a stage's loss is
    measured at its own resolution and blur, so the curve may jump where a stage starts)."""
    from matplotlib.figure import Figure

    image, target = np.asarray(image, np.float64), np.asarray(target, np.float64)
    history = np.asarray(history, np.float64)
    vmax = max(float(np.max(target)), 1e-6)
    fig = Figure(figsize=(11, 3.6))
    # [left, bottom, width, height] in figure fractions: two square images (2.3 in), the
    # colour bar beside them, the loss curve right (room for tick labels and stage names)
    ax_fit = fig.add_axes((0.065, 0.14, 0.21, 0.7))
    ax_target = fig.add_axes((0.345, 0.14, 0.21, 0.7))
    ax_loss = fig.add_axes((0.72, 0.14, 0.265, 0.7))
    ax_bar = fig.add_axes((0.575, 0.2, 0.011, 0.58))
    for ax, data, title in ((ax_fit, image, "fitted caustic"), (ax_target, target, "target")):
        shown = ax.imshow(data, cmap="gray", vmin=0.0, vmax=vmax, origin="upper",
                          extent=(-1, 1, 1, -1), interpolation="nearest")
        ax.set_title(title)
        ax.set_xlabel("x")
        ax.set_ylabel("z")
    fig.colorbar(shown, cax=ax_bar, label="irradiance / flat water")
    it = np.arange(history.size)
    ok = np.isfinite(history) & (history > 0)
    ax_loss.plot(it[ok], history[ok], color="tab:red", lw=1.5, label="loss")
    for k, end in enumerate(tuple(stage_ends)[:-1]):
        ax_loss.axvline(end, color="0.6", ls="--", lw=1, label="stage end" if k == 0 else None)
    labels = tuple(stage_labels)
    begin = 0
    for k, end in enumerate(tuple(stage_ends)):
        if k % 2:
            ax_loss.axvspan(begin, end, color="0.93", lw=0)
        if k < len(labels):
            ax_loss.text((begin + end) / 2, 1.0, labels[k], transform=ax_loss.get_xaxis_transform(),
                         ha="center", va="bottom", fontsize=7, color="0.3")
        begin = end
    if ok.any():
        ax_loss.set_yscale("log")
    ax_loss.set_xlabel("iteration")
    ax_loss.set_ylabel(ylabel)
    ax_loss.set_title("convergence", pad=14 if labels else 6)
    ax_loss.grid(True, which="both", alpha=0.3)
    ax_loss.legend(loc="upper right")
    return fig


def write_summary(path, image, target, history, stage_ends=(), *, stage_labels=(),
                  ylabel: str = "loss", dpi: int = 100) -> None:
    """Draw `summary_figure` and write it to `path` (PNG, PDF, SVG) atomically, verified."""
    from jaxcaustics.image import write_figure

    write_figure(path, summary_figure(image, target, history, stage_ends,
                                      stage_labels=stage_labels, ylabel=ylabel), dpi=dpi)


def write_drop_summary(path, fit, *, dpi: int = 100) -> None:
    """`write_summary` of an `inverse.DropFit`: the loss relative to flat water's at each
    stage (comparable across stages), each stage named by its resolution and water."""
    labels = tuple(f"{r}² map" + (f", water/{f}" if f > 1 else "") + (f", σ {s:g}" if s else "")
                   for r, s, f in tuple(fit.schedule)[len(fit.schedule) - len(fit.stage_ends):])
    write_summary(path, fit.image, fit.target, fit.relative_history(), fit.stage_ends,
                  stage_labels=labels, ylabel="loss / flat water's (≈ caustic error²)", dpi=dpi)
