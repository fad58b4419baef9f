"""Workcells: the scene format and the built-in scenes (:mod:`viik.scenes.scene`), the
generators (:mod:`viik.scenes.generator`).

The public names of both are importable from here.
"""

from viik.scenes.generator import *  # noqa: F403  (its __all__)
from viik.scenes.generator import __all__ as _generator_all
from viik.scenes.scene import *  # noqa: F403  (its __all__)
from viik.scenes.scene import __all__ as _scene_all

__all__ = [*_scene_all, *_generator_all]
