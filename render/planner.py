"""The pass planner: which passes of a frame can change its output, decided before any work.

"Skip what a scene doesn't need" (DESIGN.md): a pass that cannot change the picture is not
run. The decisions use concrete facts about the inputs, never traced values:

- `caustics`: the per-frame caustic map of the waves. Flat water has none (it throws the
  static flat-water light map, computed once and cached).
- `shadows`: the static light map of flat water (shadows of the ball, the meshes, and of the
  pool's walls under a slanting sun). Needed only for flat water with occluders; a bare pool
  under flat water and a vertical sun is lit uniformly.
- `reflection`: the mirrored-camera pass. From above, only when some geometry rises above the
  water (the walls' rim, a floating ball); otherwise the sky alone is reflected, evaluated
  exactly per pixel. From below the water surface mirrors the underwater scene (total
  internal reflection), so it runs whenever there is a scene.
- `channels`: three refraction samples with chromatic aberration, one without.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxcaustics._checks import concrete

VIEWS = ("above", "below")
REFRACTIONS = ("constant", "march")


@dataclasses.dataclass(frozen=True)
class Plan:
    """What a frame runs (hashable: it is the static configuration of the jitted frame)."""

    view: str
    caustics: bool
    shadows: bool
    reflection: bool
    channels: int
    refraction: str

    @property
    def passes(self) -> tuple[str, ...]:
        """Names of the passes that run, in order."""
        names = ["scene"]
        if self.caustics:
            names.insert(0, "caustics")
        elif self.shadows:
            names.insert(0, "shadows (cached)")
        if self.reflection:
            names.append("reflection")
        names += ["water", f"refraction ×{self.channels}", "composite"]
        return tuple(names)


def water_is_flat(height) -> bool:
    """True when concrete heights are all equal (a traced height is assumed wavy)."""
    h = concrete(height)
    return h is not None and bool(np.all(h == h.flat[0]))


def plan_frame(height, scene, *, view: str, chromatic: bool, refraction: str,
               geometry_above_water: bool, skip: bool = True) -> Plan:
    """The `Plan` of one frame. With `skip=False` every pass runs (for comparisons)."""
    flat = water_is_flat(height)
    sun = np.asarray(scene.light_dir)
    slanting = bool(sun[0] != 0 or sun[2] != 0)
    occluders = scene.sphere_radii.shape[0] + scene.n_meshes > 0 or (scene.pool and slanting)
    if not skip:
        return Plan(view, True, False, True, 3 if chromatic else 1, refraction)
    reflection = geometry_above_water if view == "above" else True
    return Plan(view, not flat, flat and occluders, reflection, 3 if chromatic else 1, refraction)
