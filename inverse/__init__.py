"""inverse: fit wave inputs (droplets, heightfields) to caustic images with optimistix."""

from importlib.metadata import PackageNotFoundError, version as _version

from .drops import (
    SUCCESS_ERROR as SUCCESS_ERROR,
    DropFit as DropFit,
    default_schedule as default_schedule,
    fit_drops as fit_drops,
)
from .rings import detect_rings as detect_rings, ring_drops as ring_drops
from .batch import (
    DropBatch as DropBatch,
    HeightfieldBatch as HeightfieldBatch,
    device_mesh as device_mesh,
    fit_drops_batch as fit_drops_batch,
    fit_heightfield_batch as fit_heightfield_batch,
)
from .freeform import HeightfieldFit as HeightfieldFit, fit_heightfield as fit_heightfield
from .drop_design import DropDesign as DropDesign, fit_drop_design as fit_drop_design
from .losses import (
    caustic_error as caustic_error,
    loss as loss,
    multiscale_loss as multiscale_loss,
    residual as residual,
    ssim_psnr as ssim_psnr,
)
from .smooth import poisson_solve as poisson_solve, smooth_solve as smooth_solve
from .transport import transport_heights as transport_heights
from .model import drop_heights as drop_heights, render_drops as render_drops
from .config import Optics as Optics
from .params import Bounds as Bounds, constrain as constrain, unconstrain as unconstrain
from .targets import (
    load_target as load_target,
    logo_target as logo_target,
    prepare_target as prepare_target,
    synthetic_target as synthetic_target,
)

try:
    __version__ = _version("jaxcaustics")
except PackageNotFoundError:  # pragma: no cover
    __version__ = "0.0.0"
