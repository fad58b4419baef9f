"""Workcells: the scene format, the built-in scenes and the workcell generator.

The public names of :mod:`viik.scenes.scene` are importable from here.
"""

from viik.scenes.scene import *  # noqa: F403  (its __all__)
from viik.scenes.scene import __all__  # noqa: F401
