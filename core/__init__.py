"""Bathywarp core: Blender-free geometry, file formats, the warp and the pipeline.

Nothing in this package imports ``bpy`` or ``mathutils`` (a test enforces it). All
arrays are float64. Frames and conventions (the same in every module):
world is local metric, right-handed, Z up; cameras follow COLMAP (x_cam = R·X + t,
+z forward, image x right, y down) and pixel coordinates are COLMAP's (the centre
of the top-left pixel is at (0.5, 0.5)) everywhere in the core. Conversion to
OpenCV's (0, 0) convention happens only at the cv2 boundary.
"""
