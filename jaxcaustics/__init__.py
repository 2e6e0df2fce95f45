"""jaxcaustics: differentiable water simulation and caustics rendering in JAX."""

from importlib.metadata import PackageNotFoundError, version as _version

from .caustics import floor_caustics as floor_caustics, floor_flux as floor_flux
from .grid import cell_centers as cell_centers, mesh as mesh, spacing as spacing
from .image import read_image as read_image, write_image as write_image
from .scene import Scene as Scene, caustic_map as caustic_map, default_scene as default_scene
from .surface import height_gradient as height_gradient, normals as normals
from .water import (
    Drops as Drops,
    WaterParams as WaterParams,
    WaterState as WaterState,
    add_drop as add_drop,
    drop_profile as drop_profile,
    energy as energy,
    laplacian as laplacian,
    max_stable_coupling as max_stable_coupling,
    rest_state as rest_state,
    simulate as simulate,
    step as step,
)

try:
    __version__ = _version("jaxcaustics")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"
