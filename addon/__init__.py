"""The Blender side of Bathywarp: a thin bpy layer over ``core``.

``register()`` registers the settings (``scene.bathywarp``), the operators
(``bathywarp.*``), the sidebar panels, the water-plane handler and the ``bathywarp`` command line
(``blender --command bathywarp VERB ...``), which runs the same
:func:`bathywarp.cli.main` as ``python -m bathywarp``.
"""
from __future__ import annotations

import bpy

_cli_handle = None


def _run_cli(argv: list[str]) -> int:
    """Entry point of ``blender --command bathywarp``: the very same function as the Python CLI."""
    from ..cli import main

    return main(list(argv), prog="blender --command bathywarp")


def register() -> None:
    global _cli_handle
    from . import handlers, operators, panels, props

    props.register()
    operators.register()
    panels.register()
    handlers.register()
    if _cli_handle is None and hasattr(bpy.utils, "register_cli_command"):
        _cli_handle = bpy.utils.register_cli_command("bathywarp", _run_cli)


def unregister() -> None:
    global _cli_handle
    from . import handlers, operators, panels, props

    if _cli_handle is not None:
        bpy.utils.unregister_cli_command(_cli_handle)
        _cli_handle = None
    handlers.unregister()
    panels.unregister()
    operators.unregister()
    props.unregister()
