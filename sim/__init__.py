"""Ground-truth simulation with Cycles (needs bpy: Blender or the bpy module)."""
