"""Exact collision checks (FCL) and what makes them fast: convex separation, signed distances,
the wrist clearance table.

The public names of :mod:`viik.collision.checker` are importable from here.
"""

from viik.collision.checker import *  # noqa: F403  (its __all__)
from viik.collision.checker import __all__  # noqa: F401
