"""``python -m bathywarp``: the command line (same verbs as ``blender --command bathywarp``)."""
import sys

from .cli import main

sys.exit(main())
