"""Map mode's policy is one frozen value: every field says why, an engine takes one, and a
changed policy changes the search (not a module global)."""

from __future__ import annotations

import ast
import dataclasses
import inspect

import numpy as np
import pytest

from viik.inference import Engine
from viik.inference.map_policy import MapModePolicy
from viik.inference.solve_options import SolveOptions
from viik.robot import PANDA
from viik.scenes import load_scene


def test_every_field_carries_its_reason():
    source = inspect.getsource(MapModePolicy)
    lines = source.splitlines()
    tree = ast.parse(source).body[0]
    fields = [node for node in tree.body if isinstance(node, ast.AnnAssign)]
    assert {f.target.id for f in fields} == {f.name for f in dataclasses.fields(MapModePolicy)}
    for node in fields:
        # a "#:" comment on the lines above the field (or above the group it belongs to)
        above = [line.strip() for line in lines[max(0, node.lineno - 8):node.lineno - 1]]
        assert any(line.startswith("#:") for line in above), node.target.id


def test_the_policy_is_frozen_and_an_engine_searches_by_the_one_it_is_given(tiny_model_dir):
    with pytest.raises(dataclasses.FrozenInstanceError):
        MapModePolicy().probe_size = 8
    scene = load_scene("env-1")
    T = PANDA.tcp_transform(PANDA.ready[None])[0]
    results = {}
    for name, policy in (("default", MapModePolicy()), ("small probe", MapModePolicy(probe_size=8,
                                                                                      small_direct=False))):
        engine = Engine(tiny_model_dir, threads=1, check_processes=1, policy=policy)
        assert engine.policy is policy
        code = engine.encode_images(np.zeros((4, 3, 128, 128), np.uint8))
        [res], _ = engine.solve(code, [T], SolveOptions(n=30, refine=True, verify=True, scene=scene, seed=0,
                                                        collision_free_only=True))
        assert res.status == "ok" and res.valid.all()
        results[name] = res
    # the same seed, another policy, another search: the 8-draw probe leaves the need to chunks
    assert not np.array_equal(results["default"].configurations, results["small probe"].configurations)
