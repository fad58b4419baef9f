"""A scene as the checks take it: validated, hashed and dumped once (:class:`PreparedScene`),
and the service's cache of recent ones by ``scene_key`` (:class:`SceneCache`)."""

from __future__ import annotations

from dataclasses import dataclass

from viik.inference.lru import WeightedLRU
from viik.scenes import Scene, scene_cache_key, scene_json

__all__ = ["PreparedScene", "SceneCache"]


@dataclass(frozen=True)
class PreparedScene:
    """A scene with what its worker tasks carry (its cache key, :func:`viik.scenes.scene_cache_key`,
    and JSON), computed once: a caller that sends many tasks for one scene (map mode's chunks)
    passes this instead of the scene (keying and dumping a workcell costs about 0.2 ms a task). The scene must not
    change while it is in use."""

    scene: Scene
    key: str
    json: str

    @staticmethod
    def of(scene: Scene | PreparedScene | None) -> PreparedScene | None:
        if scene is None or isinstance(scene, PreparedScene):
            return scene
        dumped = scene_json(scene)
        return PreparedScene(scene, scene_cache_key(scene, dumped), dumped)


class SceneCache:
    """The scenes of recent requests, prepared (:class:`PreparedScene`), by key, so that a client
    can name a scene it sent before (``scene_key``) instead of sending, and the server
    parsing, validating, dumping and hashing it again (a mesh of 80 000 faces: about 0.4 s a
    request). Bounded as the checkers' caches are, by weight (obstacles + mesh faces) and count.

    Example:
        >>> from viik.scenes import load_scene
        >>> cache = SceneCache()
        >>> prepared = cache.prepare(load_scene("env-1"))
        >>> cache.get(prepared.key) is prepared, cache.get("j" + "0" * 64)
        (True, None)
    """

    def __init__(self, entries: int = 32, weight: int | None = None) -> None:
        from viik.inference.verify import CHECKER_CACHE_WEIGHT

        self._scenes = WeightedLRU(entries, CHECKER_CACHE_WEIGHT if weight is None else weight)

    def prepare(self, scene: Scene | PreparedScene | None) -> PreparedScene | None:
        """``scene`` prepared, and kept (the cached one where the same scene was prepared before)."""
        from viik.inference.verify import scene_weight

        prepared = PreparedScene.of(scene)
        if prepared is None:
            return None
        hit = self.get(prepared.key)
        if hit is not None:
            return hit
        # (a mesh's triangles counted only for a scene not kept yet)
        return self._scenes.keep(prepared.key, prepared, scene_weight(prepared.scene))

    def get(self, key: str) -> PreparedScene | None:
        return self._scenes.get(key)


def _scene_of(scene: Scene | PreparedScene | None) -> Scene | None:
    return scene.scene if isinstance(scene, PreparedScene) else scene
