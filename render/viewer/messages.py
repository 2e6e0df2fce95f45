"""The viewer's WebSocket messages from the page: parsing and range checks.

Every message is a JSON object with a `type`. `parse` returns it with its fields checked and
normalised, or raises `MessageError` (whose text is sent back as `{"type": "error", ...}`);
nothing is changed by a message that fails here.
"""

from __future__ import annotations

import json
import math

#: Accepted ranges (inclusive) of the numbers in messages.
STRENGTH = (0.001, 0.25)  # droplet peak height, world units
RADIUS = (0.01, 0.5)  # droplet radius, world units
ORBIT = (-math.pi, math.pi)  # radians per message
STEPS = (1, 1000)
RECORD_FRAMES = (1, 240)
FIT_DROPS = (1, 8)
FIT_STEPS = (0, 200)
FIT_IMAGE_BYTES = 8 * 1024 * 1024
SAVE_FORMATS = ("png", "exr")
FIT_MODES = ("drops", "freeform")


class MessageError(ValueError):
    """A message the viewer refuses; the text says why."""


def _number(msg, key, lo, hi, default=None):
    if key not in msg:
        if default is None:
            raise MessageError(f"{msg['type']}: missing field {key!r}")
        return default
    v = msg[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise MessageError(f"{msg['type']}: {key} must be a finite number, got {v!r}")
    if not lo <= v <= hi:
        raise MessageError(f"{msg['type']}: {key} must be in [{lo:g}, {hi:g}], got {v!r}")
    return float(v)


def _integer(msg, key, lo, hi, default=None):
    v = msg.get(key, default)
    if v is None:
        raise MessageError(f"{msg['type']}: missing field {key!r}")
    if isinstance(v, bool) or not isinstance(v, int):
        raise MessageError(f"{msg['type']}: {key} must be an integer, got {v!r}")
    if not lo <= v <= hi:
        raise MessageError(f"{msg['type']}: {key} must be in [{lo}, {hi}], got {v!r}")
    return v


def _boolean(msg, key):
    v = msg.get(key)
    if not isinstance(v, bool):
        raise MessageError(f"{msg['type']}: {key} must be true or false, got {v!r}")
    return v


def _choice(msg, key, choices, default=None):
    v = msg.get(key, default)
    if v not in choices:
        raise MessageError(f"{msg['type']}: {key} must be one of {list(choices)}, got {v!r}")
    return v


def _click(msg, size):
    w, h = size
    x = _number(msg, "x_px", -math.inf, math.inf)
    y = _number(msg, "y_px", -math.inf, math.inf)
    if not (0 <= x < w and 0 <= y < h):
        raise MessageError(f"click: pixel ({x:g}, {y:g}) is outside the {w}×{h} canvas")
    return {"x_px": x, "y_px": y, "strength": _number(msg, "strength", *STRENGTH),
            "radius": _number(msg, "radius", *RADIUS)}


def _sun(msg, size):
    d = msg.get("dir")
    if (not isinstance(d, list) or len(d) != 3
            or any(isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c)
                   for c in d)):
        raise MessageError(f"sun: dir must be a list of 3 finite numbers, got {d!r}")
    return {"dir": [float(c) for c in d]}


def _fit(msg, size):
    image = msg.get("image")
    if not isinstance(image, str) or not image:
        raise MessageError("fit: image must be a base64 PNG (or data URL) string")
    if len(image) > FIT_IMAGE_BYTES * 4 // 3 + 64:
        raise MessageError(f"fit: image larger than {FIT_IMAGE_BYTES // 2**20} MiB")
    return {"image": image, "mode": _choice(msg, "mode", FIT_MODES),
            "n_drops": _integer(msg, "n_drops", *FIT_DROPS, default=3),
            "steps": _integer(msg, "steps", *FIT_STEPS, default=20)}


_FIELDS = {
    "ack": lambda m, s: {"seq": _integer(m, "seq", 0, 2**62)},
    "click": _click,
    "orbit": lambda m, s: {"dyaw": _number(m, "dyaw", *ORBIT, default=0.0),
                           "dpitch": _number(m, "dpitch", *ORBIT, default=0.0)},
    "view": lambda m, s: {"below": _boolean(m, "below")},
    "sun": _sun,
    "chromatic": lambda m, s: {"on": _boolean(m, "on")},
    "pause": lambda m, s: {"on": _boolean(m, "on")},
    "step": lambda m, s: {"n": _integer(m, "n", *STEPS, default=1)},
    "reset": lambda m, s: {},
    "save": lambda m, s: {"format": _choice(m, "format", SAVE_FORMATS, default="png")},
    "record": lambda m, s: {"frames": _integer(m, "frames", *RECORD_FRAMES)},
    "fit": _fit,
}

#: The message types the page may send.
TYPES = tuple(_FIELDS)


def parse(text, size: tuple[int, int]) -> dict:
    """Check one message (`text`: the JSON string) for a `size = (width, height)` canvas.

    **Returns:** `{"type": ..., **fields}` with numbers as floats/ints in range.
    **Raises:** `MessageError` naming the field and the bound.
    """
    if not isinstance(text, str):
        raise MessageError("messages must be JSON text")
    try:
        msg = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as e:
        raise MessageError(f"malformed JSON: {e}") from None
    if not isinstance(msg, dict):
        raise MessageError(f"a message must be a JSON object, got {type(msg).__name__}")
    kind = msg.get("type")
    if kind not in _FIELDS:
        raise MessageError(f"unknown message type {kind!r}; expected one of {list(TYPES)}")
    return {"type": kind, **_FIELDS[kind](msg, size)}
