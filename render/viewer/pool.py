"""`Pool`: the shared water that every page sees, stepped at a fixed rate in a thread."""

from __future__ import annotations

import threading
import time

import jax
import jax.numpy as jnp

import jaxcaustics as jc


class Pool:
    """The water state, changed only under a lock: drops, steps, the fixed-rate loop.

    - `size`: water grid `N`; `params`: `jaxcaustics.WaterParams`.
    - `max_height`: refuse drops that would lift the water above this (world units; the
      caustic maps need the water well above the floor).
    - `rate`: simulation steps per second of wall time, whatever the pages draw. When the
      machine falls behind, at most `max_catch_up` steps are run per tick and the rest of the
      lag is dropped (the simulation slows down rather than bursting).

    `version` increases with every change of the state, so a renderer can skip unchanged water.
    """

    def __init__(self, size: int = 128, params: jc.WaterParams | None = None, *, rate: float = 60.0,
                 max_catch_up: int = 4, max_height: float = 0.5):
        if not rate > 0:
            raise ValueError(f"rate must be > 0 steps per second, got {rate!r}")
        self.params = params or jc.WaterParams()
        self.state = jc.rest_state(size)
        self.size = size
        self.rate = float(rate)
        self.max_catch_up = int(max_catch_up)
        self.max_height = float(max_height)
        self.paused = False
        self.steps = 0
        self.version = 0
        self.measured_rate = 0.0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._changed = threading.Condition()
        # compile before the first tick and the first click (a click compiling under the
        # lock would stall the simulation and every page's frames)
        jax.block_until_ready(jc.step(self.state, self.params))
        float(jnp.max(jnp.abs(jc.add_drop(self.state, (0.0, 0.0), 0.1, 0.0).height)))

    # -- changes ---------------------------------------------------------------------------
    def _bump(self) -> None:
        self.version += 1
        with self._changed:
            self._changed.notify_all()

    def drop(self, x: float, z: float, radius: float, strength: float) -> None:
        """A droplet at `(x, z)` (world units), `jaxcaustics.add_drop`.

        **Raises:** `ValueError` (the water unchanged) if the crest would pass `max_height`.
        """
        with self._lock:
            state = jc.add_drop(self.state, (x, z), radius, strength)
            top = float(jnp.max(jnp.abs(state.height)))
            if top > self.max_height:
                raise ValueError(f"click: the water would rise to {top:.3g} > {self.max_height:g} "
                                 "world units; let the waves settle first")
            self.state = state
            self._bump()

    def advance(self, n: int = 1) -> None:
        """`n` steps of the water now (also while paused)."""
        with self._lock:
            state = self.state
            for _ in range(n):
                state = jc.step(state, self.params)
            self.state = state
            self.steps += n
            self._bump()

    def reset(self) -> None:
        """Water at rest."""
        with self._lock:
            self.state = jc.rest_state(self.size)
            self._bump()

    def snapshot(self) -> tuple[jc.WaterState, int, int]:
        """`(state, version, steps)` at one instant (the state is immutable)."""
        with self._lock:
            return self.state, self.version, self.steps

    def wait_change(self, version: int, timeout: float) -> None:
        """Block until `version` is out of date or `timeout` seconds pass."""
        with self._changed:
            if self.version == version:
                self._changed.wait(timeout)

    # -- the fixed-rate loop ---------------------------------------------------------------
    def start(self) -> None:
        """Start stepping in a daemon thread (idempotent)."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._loop, name="jaxcaustics-pool", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Stop the loop and wait for it."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    def _loop(self) -> None:
        period = 1.0 / self.rate
        due = time.monotonic()
        window_t, window_steps = due, 0
        while not self._stop.is_set():
            now = time.monotonic()
            if not self.paused:
                n = min(self.max_catch_up, max(1, int((now - due) / period) + 1))
                self.advance(n)
                window_steps += n
                due += n * period
                if now - due > 0.25:  # too far behind: drop the lag
                    due = now
            else:
                due = now + period
                window_t, window_steps = now, 0  # the rate measures running time only
            if now - window_t >= 1.0:
                self.measured_rate = window_steps / (now - window_t)
                window_t, window_steps = now, 0
            self._stop.wait(max(0.0, due - time.monotonic()))
