"""The browser viewer: `jaxcaustics view` serves the live pool on a local web page.

Modules: `renderer` (the renderer protocol, `TopDownRenderer`), `pool` (the shared water,
stepped at a fixed rate), `messages` (the page's messages and their checks), `frames`
(encodings), `fitting` (the fit panel), `server` (aiohttp app, WebSocket `/ws`), `cli`.

**WebSocket protocol** (JSON text; frames as binary JPEG right after their `frame` message).

Page → server:
`ack {seq}` (frame `seq` drawn; the next frame follows only after it) ·
`click {x_px, y_px, strength, radius}` (frame pixels; a drop where the ray meets the water) ·
`orbit {dyaw, dpitch}` (radians) · `view {below}` · `sun {dir: [x, y, z]}` ·
`chromatic {on}` · `pause {on}` · `step {n=1}` · `reset` · `save {format: png|exr}` ·
`record {frames}` · `fit {image: base64 PNG/JPEG or data URL, mode: drops|freeform,
n_drops=3, steps=20}`.

Server → page:
`hello {width, height, renderer, rate, water, types, paused, below, chromatic, sun}` ·
`frame {seq, step, t, age_ms, timings{pass: ms}, render_fps, sim_rate, clients}` + binary JPEG ·
`state {paused, below, chromatic, sun}` (to every page, after a change) ·
`drop {x, z, radius, strength}` (reply to a click) · `file {name, mime, data: base64}`
(reply to save/record) · `record_started`, `record_progress {done, total}` ·
`fit_started`, `fit_progress {stage, loss, seconds[, image]}`, `fit_done {mode, loss, history,
image, target[, drops]}` · `error {message}` (the message changed nothing).
"""

from .renderer import Renderer as Renderer, TopDownRenderer as TopDownRenderer, make_renderer as make_renderer
