"""render: the rasteriser and compositor built on jaxcaustics.

Cameras (`look_at`, `orthographic`, `mirror`, `project`, `pixel_ray`, `unproject_to_plane`),
the rasteriser (`rasterize` → `Fragments` → `interpolate`), rays against the water's
heightfield (`render.heightfield`), meshes (`grid_mesh`, ...), shading
(`render.shade`), and the frame pipeline (`render_frame`, `Renderer`, `default_camera`, the
pass planner `Plan`) with its output encoding (`render.output`). The browser viewer is
`render.viewer`.
"""

from .camera import (
    Camera as Camera,
    clip_to_pixels as clip_to_pixels,
    linear_depth as linear_depth,
    look_at as look_at,
    mirror as mirror,
    orthographic as orthographic,
    pixel_ray as pixel_ray,
    project as project,
    to_camera_space as to_camera_space,
    unproject_to_plane as unproject_to_plane,
)
from .mesh import (
    box_pool as box_pool,
    grid_faces as grid_faces,
    grid_mesh as grid_mesh,
    grid_vertices as grid_vertices,
    icosphere as icosphere,
)
from .raster import (
    Fragments as Fragments,
    clip_near as clip_near,
    default_budgets as default_budgets,
    default_max_clipped as default_max_clipped,
    interpolate as interpolate,
    rasterize as rasterize,
    rasterize_clip as rasterize_clip,
    work_needed as work_needed,
)
from .frame import (
    DISPERSION as DISPERSION,
    Renderer as Renderer,
    default_camera as default_camera,
    render_frame as render_frame,
)
from .planner import Plan as Plan
from . import heightfield as heightfield
