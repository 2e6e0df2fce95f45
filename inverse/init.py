"""Starting points for drop fits: a matched filter on the target's caustic modulation.

For small drops the caustic is nearly linear in the heights and, away from the walls, nearly
translation-invariant: `target − 1 ≈ Σ_m s_m · T_r(x − c_m)` with `T_r` the modulation of a
unit-strength drop of radius `r` at the pool's centre. Greedy matching pursuit over a few
template radii (FFT cross-correlation, numpy/scipy, no tracing) picks centre, sign and
strength of one drop at a time and subtracts its template. The fits then refine these.

`fall_time_scores` is the same idea along time for a drop whose centre is known (a ring
candidate): one simulated drop at that centre, scored at every age and both signs against the
target (the only traced code here).
"""

from __future__ import annotations

import equinox as eqx
import numpy as np

TEMPLATE_RADII = (0.06, 0.12, 0.2)
"""Template drop radii, world units."""

TEMPLATE_STRENGTH = 0.01
"""Strength of the template drop (small: the linear regime), world units."""


def _place(template: np.ndarray, di: int, dj: int) -> np.ndarray:
    """`template` shifted by `(di, dj)` pixels, zero-filled."""
    r = template.shape[0]
    out = np.zeros_like(template)
    si, sj = slice(max(0, di), min(r, r + di)), slice(max(0, dj), min(r, r + dj))
    ti, tj = slice(max(0, -di), min(r, r - di)), slice(max(0, -dj), min(r, r - dj))
    out[si, sj] = template[ti, tj]
    return out


def matched_drops(target: np.ndarray, templates: dict, n_drops: int, bounds, *,
                  center_limit: float = 0.85, separation: float = 0.15) -> np.ndarray:
    """Greedy matching pursuit: `(n_drops, 4)` rows `(x, z, radius, strength)`.

    **Arguments:** `target`, `(R, R)` with mean 1; `templates`, `{radius: (R, R) modulation per
    unit strength of a drop at the pool centre}`; `bounds`, an `inverse.Bounds`;
    `separation`, world units: a new pick keeps this far from earlier ones (the subtraction is
    only linear, so a strong drop leaves residue at its own place).
    """
    from scipy.signal import fftconvolve

    r = target.shape[0]
    resid = np.asarray(target, np.float64) - 1.0
    pix = 2.0 / r
    centers = -1 + (np.arange(r) + 0.5) * pix
    mask = np.abs(centers) <= center_limit
    mask = mask[:, None] & mask[None, :]
    zz, xx = np.meshgrid(centers, centers, indexing="ij")
    # The template's drop sits at world (0, 0): pixel r/2 - 0.5.
    c0 = r / 2 - 0.5
    rows = []
    for _ in range(n_drops):
        best = None
        for radius, t in templates.items():
            energy = float(np.sum(t * t))
            if energy <= 0:
                continue
            corr = fftconvolve(resid, t[::-1, ::-1], mode="same")
            # fftconvolve 'same' centres the kernel at index r // 2.
            score = np.where(mask, corr * corr / energy, -np.inf)
            k = int(np.argmax(score))
            i, j = divmod(k, r)
            if best is None or score[i, j] > best[0]:
                best = (score[i, j], i, j, radius, corr[i, j] / energy)
        if best is None:
            rows.append((0.0, 0.0, TEMPLATE_RADII[1], 0.0))
            continue
        _, i, j, radius, amp = best
        # Shift from the template's centre pixel to (i, j) (half-pixel offsets for even R).
        x, z = -1 + (j - (r // 2) + c0 + 0.5) * pix, -1 + (i - (r // 2) + c0 + 0.5) * pix
        lo, hi = (float(v) for v in np.asarray(bounds.strength))
        s = float(np.clip(amp, 0.9 * lo, 0.9 * hi))
        rows.append((x, z, radius, s))
        mask = mask & ((xx - x) ** 2 + (zz - z) ** 2 > separation**2)
        resid = resid - amp * _place(templates[radius], i - r // 2, j - r // 2)
    return np.asarray(rows, np.float64)


def jitter(theta: np.ndarray, count: int, bounds, rng: np.random.Generator, *,
           center: float = 0.04, radius: float = 0.25, strength: float = 0.2) -> np.ndarray:
    """`count` perturbed copies `(count, M, K)` of `theta` (the first is `theta` itself)."""
    out = np.repeat(theta[None], count, axis=0).astype(np.float64)
    if count > 1:
        m = theta.shape[0]
        out[1:, :, :2] += rng.normal(0, center, (count - 1, m, 2))
        out[1:, :, 2] *= np.exp(rng.normal(0, radius, (count - 1, m)))
        out[1:, :, 3] *= np.exp(rng.normal(0, strength, (count - 1, m)))
    c = float(bounds.center)
    out[..., :2] = np.clip(out[..., :2], -0.9 * c, 0.9 * c)
    lo, hi = (float(v) for v in np.asarray(bounds.radius))
    out[..., 2] = np.clip(out[..., 2], lo * 1.05, hi * 0.95)
    lo, hi = (float(v) for v in np.asarray(bounds.strength))
    out[..., 3] = np.clip(out[..., 3], 0.95 * lo, 0.95 * hi)
    return out


def random_drops(n_drops: int, bounds, rng: np.random.Generator, *, steps: int | None = None):
    """Random drops `(M, 4)` (or `(M, 5)` with fall times in `[0, steps)`): centres in ±0.7."""
    m = n_drops
    rows = np.stack(
        [
            rng.uniform(-0.7, 0.7, m),
            rng.uniform(-0.7, 0.7, m),
            np.full(m, np.sqrt(float(bounds.radius[0]) * float(bounds.radius[1]))),
            rng.choice([-1.0, 1.0], m) * 0.25 * float(np.max(np.abs(np.asarray(bounds.strength)))),
        ],
        axis=1,
    )
    if steps is not None:
        rows = np.concatenate([rows, rng.uniform(0, max(steps - 1, 0), (m, 1))], axis=1)
    return rows


# --------------------------------------------------------------------------------------------
# Fall time and sign of a ring candidate: a matched filter over the drop's age.

AGE_FRAMES = 64
"""At most this many ages are scored per candidate (`fall_time_scores`)."""


def _age_scores(centers, radius, strength, target, water, optics, n: int, steps: int,
                stride: int, resolution: int):
    """`(K, F, 2)` cosines between `target − 1` and the caustic modulation of one drop (bump,
    dent) at each of `centers` `(K, 2)`, `F = steps // stride` ages `stride, 2·stride, …`."""
    import jax
    import jax.numpy as jnp

    import jaxcaustics as jc
    from jaxcaustics.water import WaterState, drop_profile

    from .model import caustics

    dtype = target.dtype
    d_t = target / jnp.mean(target) - 1
    d_t = d_t - jnp.mean(d_t)

    def cosine(img):
        d = img / jnp.mean(img) - 1
        d = d - jnp.mean(d)
        return jnp.sum(d * d_t) / (jnp.sqrt(jnp.sum(d * d) * jnp.sum(d_t * d_t)) + 1e-12)

    def one(c):
        h0 = drop_profile(n, c, radius, strength, dtype)
        _, frames = jc.simulate(WaterState(h0, jnp.zeros_like(h0)), water, steps,
                                save_every=stride)
        return jax.lax.map(lambda h: jnp.stack([cosine(caustics(h, optics, resolution)),
                                                cosine(caustics(-h, optics, resolution))]),
                           frames)

    return jax.lax.map(one, centers)


def fall_time_scores(target, centers, steps: int, n: int, *, water=None, optics=None,
                     radius: float = 0.1, strength: float = 0.02):
    """Score every age and sign of a drop at each ring candidate's centre.

    A drop's caustic rings are a function of its age (updates since it fell) and its sign;
    the rings of other drops are not concentric with it and average out. For each centre the
    drop (`radius`, `±strength`, world units) is simulated on `water` from its fall to the end
    of the run and its floor caustic (`optics`, at the target's resolution) is compared with
    `target` by the cosine of their zero-mean modulations.

    **Arguments:** `target` `(R, R)` (mean 1); `centers` `(K, 2)` world units; `steps`
    updates in the run and `n` the water grid it runs on; `water` default `WaterParams()`,
    `optics` default `Optics()`.

    **Returns:** `(fall_time, sign, score)`, each `(K,)`: the best fall time (updates, in
    `[0, steps − 1]`), its sign (`+1` bump, `−1` dent) and cosine; and `(K, F, 2)` all
    cosines, `F` ages `stride, 2·stride, …` (`stride = ⌈steps / AGE_FRAMES⌉`) by sign.
    """
    import jax
    import jax.numpy as jnp

    import jaxcaustics as jc

    from .config import Optics

    water = jc.WaterParams() if water is None else water
    optics = Optics() if optics is None else optics
    centers = np.asarray(centers, np.float64).reshape(-1, 2)
    k = centers.shape[0]
    if k == 0 or steps < 1:
        z = np.zeros(k)
        return (z, np.ones(k), z), np.zeros((k, 0, 2))
    stride = max(1, -(-steps // AGE_FRAMES))
    frames = steps // stride
    dtype = jnp.result_type(float)
    t = jnp.asarray(target, dtype)
    scores = np.asarray(_age_scores_jit(jnp.asarray(centers, dtype), jnp.asarray(radius, dtype),
                           jnp.asarray(strength, dtype), t, water, optics, n, frames * stride,
                           stride, int(t.shape[0])), np.float64)
    flat = scores.reshape(k, -1)
    best = np.argmax(flat, axis=1)
    age = (best // 2 + 1) * stride
    sign = np.where(best % 2 == 0, 1.0, -1.0)
    fall = np.clip(steps - age, 0, max(steps - 1, 0)).astype(np.float64)
    return (fall, sign, flat[np.arange(k), best]), scores



_age_scores_jit = eqx.filter_jit(_age_scores)


# --------------------------------------------------------------------------------------------
# Centres, ages and signs together: a matched filter in space and time.

TEMPLATE_AGE_RADII = (0.07, 0.1, 0.14)
"""Drop radii (world units) of the space-time templates (`space_time_drops`)."""


def _free_templates(n: int, steps: int, stride: int, water, optics, resolution: int, radius,
                    strength, width: float = 2):
    """`(F, 2, W·R, W·R)` caustic modulation of one drop (bump, dent) at the centre of a
    wall-free pool `width` (`W`) times as wide, after `stride, 2·stride, …` updates: the world
    scaled by `1/W` (radius, strength, depth) on a `W·n` grid, so that cells and map pixels
    keep the pool's size (`W·n` and `W·R` must be integers)."""
    import jax
    import jax.numpy as jnp

    import jaxcaustics as jc
    from jaxcaustics.water import WaterState, drop_profile

    from .model import caustics

    dtype = radius.dtype
    scaled = eqx.tree_at(lambda o: o.depth, optics, optics.depth / width)
    h0 = drop_profile(round(width * n), jnp.zeros(2, dtype), radius / width, strength / width,
                      dtype)
    _, frames = jc.simulate(WaterState(h0, jnp.zeros_like(h0)), water, steps, save_every=stride)
    m = round(width * resolution)
    return jax.lax.map(lambda h: jnp.stack([caustics(h, scaled, m) - 1,
                                            caustics(-h, scaled, m) - 1]), frames)


def _free_templates_program():
    from ._programs import program

    return program("free_templates", _free_templates)


_free_templates_jit = _free_templates_program()
"""`_free_templates` compiled (kept across runs where JAX's persistent cache is on)."""


MIRROR_REACH = 0.5
"""`space_time_drops` adds the walls' mirror images once the rings can travel this far (world
units: the long-wave speed times the run, plus a drop radius)."""


def _mirror_index(j: np.ndarray, r: int, width: int) -> list:
    """Offsets (template-window index, see `space_time_drops`) of a pool centre's index `j`
    and of its mirror images in the walls `x = ±1` (kept where the window reaches them)."""
    top = (width - 1) * r
    out = [j]
    for k in ((width - 2) * r - j, width * r - j):  # images at 2 − x and −2 − x
        if np.all((k >= 0) & (k <= top)):
            out.append(k)
    return out


def space_time_drops(target, n_drops: int, steps: int, n: int, *, water=None, optics=None,
                     radii=TEMPLATE_AGE_RADII, strength: float = 0.02, center_limit: float = 0.85,
                     separation: float = 0.12, frames: int = AGE_FRAMES,
                     resolution: int = 64, last_age_only: bool = False):
    """Greedy matching pursuit over centre, age, sign and radius: `(n_drops, 6)` rows
    `(x, z, radius, strength, fall_time, score)`, in the order picked.

    The templates are one drop's caustic modulation at every `stride`-th age in a wall-free
    pool (`_free_templates`, rendered once per radius); the reflecting walls are their mirror
    images (`x → ±2 − x`, `z` alike: the heights of a drop in the pool are the sum of its
    images' in free water, and for small modulations so is the caustic). Each template is
    correlated with the target's modulation at every centre by FFT, images summed, and
    scored by `corr² / energy`, `energy` counting only the part inside the pool (old rings
    that mostly left it still score). The best pick is subtracted (its fitted amplitude times
    its template) before the next.

    **Arguments:** `target` `(R, R)` with mean 1, box-averaged to at most `resolution`
    pixels (64: enough for starts, and fast); `steps` updates on an `(n, n)` grid (`R` need
    not be `n`: run it on a coarse stage); `water`, `optics` defaults as elsewhere;
    `last_age_only`: every drop fell at update 0 (pinned fall times).
    """
    import jax.numpy as jnp
    from scipy import fft as sfft

    import jaxcaustics as jc

    from .config import Optics
    from .rings import ring_speed
    from .targets import resample

    water = jc.WaterParams() if water is None else water
    optics = Optics() if optics is None else optics
    t = np.asarray(target, np.float64)
    if t.shape[0] > resolution:
        t = resample(t, resolution)
    r = t.shape[0]
    if n_drops == 0 or steps < 1:
        return np.zeros((0, 6))
    stride = steps if last_age_only else max(1, -(-steps // frames))
    f = steps // stride
    dtype = jnp.result_type(float)
    # template width W (pools): its window reaches centres in ±(W − 1); W = 4 holds the first
    # mirror images of every pool centre, needed once the rings can reach a wall
    reach = float(np.sqrt(float(np.asarray(water.coupling)))) * steps * 2.0 / n + max(radii)
    width = 4 if reach > MIRROR_REACH else 2
    top = (width - 1) * r  # window offsets u ∈ [0, top] of a W-pool-wide template
    pix = 2.0 / r
    u = np.arange(top + 1)
    cu = (width - 1) - u * pix  # the drop centre of window offset u (world units)
    pool = np.flatnonzero(np.abs(cu) <= 1.0)
    cx = cu[pool]
    allowed = np.abs(cx) <= center_limit
    mask = allowed[:, None] & allowed[None, :]
    xx, zz = np.meshgrid(cx, cx)
    # the rings need only a pool of half-width reach + margin: simulate that (zero beyond)
    half = int(np.ceil((reach + 0.3) * r / 2))  # pixels
    sim = 2 * half / r  # its width in pools
    if sim >= width or abs(sim * n - round(sim * n)) > 1e-9:
        sim, half = float(width), width * r // 2
    pad = width * r // 2 - half
    # correlations of the (2·half)² template with the R² target at every overlapping shift,
    # by FFT of size L ≥ 2·half + R − 1; window offset u reads shift u − pad (zero if none);
    # the batched (F, 2, L, L) transforms use every core (`workers=-1`)
    size = sfft.next_fast_len(2 * half + r)
    shape = (size, size)
    windows = _mirror_index(pool, r, width)  # window offsets of each centre and its images
    images = []
    for idx in windows:
        w = idx - pad
        images.append((np.mod(w, size), ((w >= -(r - 1)) & (w <= 2 * half - 1)).astype(np.float32)))

    def gather(a):  # (..., L, L) circular correlation → (..., P, P) summed over the images
        return sum(a[..., iz[:, None], ix[None, :]] * (vz[:, None] * vx[None, :])
                   for iz, vz in images for ix, vx in images)

    ones = np.zeros(shape, np.float32)
    ones[:r, :r] = 1.0
    f_ones = np.conj(sfft.rfft2(ones))
    temps = []  # (radius, FFT of the templates, image-summed visible energy, padded templates)
    for rad in radii:
        tm = np.asarray(_free_templates_jit(n, f * stride, stride, water, optics, r,
                                            jnp.asarray(rad, dtype), jnp.asarray(strength, dtype),
                                            sim), np.float32)  # (F, 2, 2·half, 2·half)
        ft = sfft.rfft2(tm, s=shape, workers=-1)
        energy = gather(sfft.irfft2(sfft.rfft2(tm * tm, s=shape, workers=-1) * f_ones, s=shape,
                                         workers=-1))
        if pad:
            tm = np.pad(tm, ((0, 0), (0, 0), (pad, pad), (pad, pad)))  # (F, 2, W·R, W·R)
        temps.append((rad, ft, energy, tm))
    resid = (t / t.mean() - 1.0).astype(np.float32)
    rows = []
    for _ in range(n_drops):
        fd = np.conj(sfft.rfft2(resid, s=shape))
        best = None
        for rad, ft, energy, tm in temps:
            # corr[u, v] = Σ_p T_W[u + p] · D[p], T_W the template padded to W pools
            corr = gather(sfft.irfft2(ft * fd, s=shape, workers=-1))
            score = np.where(mask & (corr > 0), corr**2 / np.maximum(energy, 1e-12), -np.inf)
            k = int(np.argmax(score))
            a, sg, i, j = np.unravel_index(k, score.shape)
            if best is None or score[a, sg, i, j] > best[0]:
                best = (score[a, sg, i, j], rad, a, sg, i, j,
                        corr[a, sg, i, j] / max(energy[a, sg, i, j], 1e-12), tm)
        if best is None or not np.isfinite(best[0]):
            break
        sc, rad, a, sg, i, j, amp, tm = best
        x, z = cx[j], cx[i]
        s = (1.0 if sg == 0 else -1.0) * strength * amp
        age = (a + 1) * stride
        rows.append((x, z, rad, s, float(np.clip(steps - age, 0, steps - 1)), sc))
        for iz in windows:
            for ix in windows:
                wi, wj = iz[i], ix[j]
                resid = resid - amp * tm[a, sg, wi:wi + r, wj:wj + r]
        mask = mask & ((xx - x) ** 2 + (zz - z) ** 2 > separation**2)
    return np.asarray(rows, np.float64).reshape(-1, 6)
