"""Underwater scenes: their primitives, exact ray intersection, light space and caustic maps."""

from .intersect import Hit as Hit
from .intersect import horizontal_plane as horizontal_plane
from .intersect import intersect as intersect
from .primitives import Material as Material
from .primitives import load_mesh as load_mesh
from .primitives import sand_ripples as sand_ripples
from .primitives import tile_texture as tile_texture
from .scene import Scene as Scene
from .scene import default_scene as default_scene
from .caustic_map import caustic_flux as caustic_flux
from .caustic_map import caustic_map as caustic_map
from .environment import EnvironmentMap as EnvironmentMap
from .environment import environment_map as environment_map
from .light import LightFrame as LightFrame
from .light import light_frame as light_frame
from .reference import caustic_map_reference as caustic_map_reference
from .presets import PRESETS as PRESETS
from .presets import preset as preset
