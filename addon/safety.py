"""Operators fail cleanly: one line reported, the scene as it was before.

:func:`guarded` wraps an operator's ``execute``/``invoke``: it snapshots the panel's
settings and the names of the data-blocks an operator may create; when the
operator raises, or ends ``{"CANCELLED"}``, the settings are put back and the new
data-blocks removed. The reported line is the CLI's (:func:`core.errors.fault_line`).
The run state (:data:`.props.RUN_STATE`: running, progress, status lines) is not put
back: it shows how the operator ended. A long operator's last step (its result into
Blender data, after its job ended) goes through :func:`run_guarded` on its own.
"""
from __future__ import annotations

import functools
import traceback

import bpy

from ..core.errors import fault_line, is_user_fault
from .props import RUN_STATE

_DATA = ("objects", "meshes", "curves", "materials", "images", "collections", "cameras", "texts")


def fail(op: bpy.types.Operator, exc: BaseException) -> set[str]:
    """Report ``exc`` as one line (a bug also prints its traceback to the console)."""
    if not is_user_fault(exc):
        traceback.print_exception(type(exc), exc, exc.__traceback__)
    op.report({"ERROR"}, fault_line(exc))
    return {"CANCELLED"}


def _settings(scene: bpy.types.Scene) -> dict:
    s = scene.bathywarp
    out = {}
    for prop in s.bl_rna.properties:
        if prop.identifier in RUN_STATE or prop.identifier == "rna_type" or prop.is_readonly \
                or prop.type == "COLLECTION":
            continue
        value = getattr(s, prop.identifier)
        out[prop.identifier] = tuple(value) if getattr(prop, "is_array", False) else value
    return out


def _snapshot(scene: bpy.types.Scene) -> tuple[dict, dict]:
    return _settings(scene), {kind: set(getattr(bpy.data, kind).keys()) for kind in _DATA}


def _restore(scene: bpy.types.Scene, snap: tuple[dict, dict]) -> None:
    settings, names = snap
    for kind in _DATA:
        coll = getattr(bpy.data, kind)
        for name in set(coll.keys()) - names[kind]:
            coll.remove(coll[name])
    s = scene.bathywarp
    for key, value in settings.items():
        try:
            if isinstance(value, bpy.types.ID) and value.name not in bpy.data.objects:
                value = None
            if getattr(s, key) != value:
                setattr(s, key, value)
        except (AttributeError, TypeError, ReferenceError):
            pass


def run_guarded(op: bpy.types.Operator, context: bpy.types.Context, call) -> set[str]:
    """``call()`` under the guard: on an exception or ``{"CANCELLED"}`` the scene as it was before."""
    snap = _snapshot(context.scene)
    try:
        result = call()
    except Exception as exc:   # every fault ends as one reported line and the scene as it was
        _restore(context.scene, snap)
        return fail(op, exc)
    if result == {"CANCELLED"}:
        _restore(context.scene, snap)
    return result


def guarded(method):
    """Decorate ``execute(self, context)`` or ``invoke(self, context, event)``.

    Blender checks the argument count of these methods, so each gets a wrapper of its own shape.
    """
    if method.__name__ == "invoke":
        @functools.wraps(method)
        def invoke(self, context, event):
            return run_guarded(self, context, lambda: method(self, context, event))
        return invoke

    @functools.wraps(method)
    def execute(self, context):
        return run_guarded(self, context, lambda: method(self, context))
    return execute
