"""The few bpy helpers the add-on and the simulator share: core data to Blender data, nothing else.

``mesh_from_grid`` (a core grid mesh as a Blender mesh), ``pose_matrix`` (a COLMAP pose
as a Blender world matrix) and ``clear_collection``. No geometry is computed here.
"""
from __future__ import annotations

import bpy
import mathutils
import numpy as np

from ..core.camera import Pose
from ..core.meshgrid import GridMesh

#: Camera axes: COLMAP's (x right, y down, z forward) to Blender's (x right, y up, looking down -z).
BLENDER_FROM_COLMAP = np.diag([1.0, -1.0, -1.0])


def pose_matrix(pose: Pose) -> mathutils.Matrix:
    """The Blender world matrix of a camera with this world-from-camera pose."""
    m = np.eye(4)
    m[:3, :3] = pose.rotation @ BLENDER_FROM_COLMAP
    m[:3, 3] = pose.centre
    return mathutils.Matrix(m.tolist())


def mesh_from_grid(name: str, grid: GridMesh) -> bpy.types.Mesh:
    """A Blender mesh of a core grid mesh, filled with foreach_set (no per-vertex Python)."""
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(grid.vertices))
    mesh.vertices.foreach_set("co", grid.vertices.astype(np.float32).ravel())
    mesh.loops.add(grid.quads.size)
    mesh.loops.foreach_set("vertex_index", grid.quads.ravel())
    mesh.polygons.add(len(grid.quads))
    mesh.polygons.foreach_set("loop_start", (np.arange(len(grid.quads)) * 4).astype(np.int32))
    mesh.update(calc_edges=True)
    return mesh


def clear_collection(coll: bpy.types.Collection) -> None:
    """Remove the collection's objects, and their data when nothing else uses it."""
    for obj in list(coll.objects):
        data = obj.data
        bpy.data.objects.remove(obj)
        if data is not None and data.users == 0:
            {bpy.types.Mesh: bpy.data.meshes, bpy.types.Camera: bpy.data.cameras,
             bpy.types.Curve: bpy.data.curves}.get(type(data), bpy.data.meshes).remove(data)
