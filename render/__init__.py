"""render: the rasteriser and compositor built on jaxcaustics (scenes, cameras, shading).

Empty for now; the frame pipeline lands with the general-scene issues.
"""
