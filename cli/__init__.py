"""The command line, beside the core: ``python -m bathywarp VERB`` and ``blender --command bathywarp VERB``.

One module per group of verbs (``plan``, ``simulate``, ``correct``, ``accuracy``), the flags
they share in ``flags``, and the entry point in ``main``. The core never imports this package.
"""
from .main import PROG, build_parser, main

__all__ = ["PROG", "build_parser", "main"]
