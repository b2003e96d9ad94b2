"""Keep the water level in step with the water plane while the user drags it."""
from __future__ import annotations

import bpy
from bpy.app.handlers import persistent

from . import convert


@persistent
def on_depsgraph_update(scene, depsgraph) -> None:
    s = getattr(scene, "bathywarp", None)
    if s is None or s.water_object is None:
        return
    for update in depsgraph.updates:
        if update.is_updated_transform and getattr(update.id, "original", None) == s.water_object:
            convert.water_level_changed(scene, from_property=False)
            return


def register() -> None:
    bpy.app.handlers.depsgraph_update_post.append(on_depsgraph_update)


def unregister() -> None:
    if on_depsgraph_update in bpy.app.handlers.depsgraph_update_post:
        bpy.app.handlers.depsgraph_update_post.remove(on_depsgraph_update)
