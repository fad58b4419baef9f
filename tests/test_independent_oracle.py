"""What a user receives, judged by geometry built here from the public contract alone.

Every configuration ``POST /solve`` returns is re-judged with nothing of viik's collision or
kinematics code: forward kinematics by pytorch-kinematics from the shipped URDF, each link's
mesh loaded from its file by trimesh, each obstacle built by python-fcl from the request's JSON
as the scene format documents it (box ``size`` the full extent, cylinder and capsule along local
z, quaternions w-first), every pair tested by ``fcl.collide``. The response's ``valid``,
``self_collision`` and ``env_collision`` must be what this oracle says, ``found`` must count
the valid ones, and a map-mode request left short must have no free solution the oracle can
find among closed-form candidates. Scenes: random rotated primitives of every kind and meshes.
"""

from __future__ import annotations

import base64
import io
import math

import fcl
import numpy as np
import pytest
import torch
import trimesh

from tests.test_service import call
from viik.robot import PANDA, URDF_PATH

SCENES = 4
POSITION_TOLERANCE_M, ANGLE_TOLERANCE_RAD = 1e-3, math.radians(0.5)


def _bvh(vertices, faces) -> fcl.BVHModel:
    model = fcl.BVHModel()
    model.beginModel(len(vertices), len(faces))
    model.addSubModel(np.asarray(vertices, float), np.asarray(faces, np.int64))
    model.endModel()
    return model


def _rotation(w: float, x: float, y: float, z: float) -> np.ndarray:
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


class Oracle:
    """The robot's links from their files, FK from the URDF, obstacles from scene JSON."""

    def __init__(self) -> None:
        import pytorch_kinematics as pk

        self.chain = pk.build_chain_from_urdf(URDF_PATH.read_text()).to(dtype=torch.float64)
        self.links = list(PANDA.link_names)
        meshes = {name: trimesh.load(PANDA.mesh_file(name), force="mesh") for name in self.links}
        self.meshes = {name: _bvh(m.vertices, m.faces) for name, m in meshes.items()}
        self.pairs = PANDA.self_collision_pairs      # the documented allowed-collision set
        self.env_links = [i for i in range(len(self.links)) if self.links[i] != "panda_link0"]

    @staticmethod
    def obstacle(o: dict) -> fcl.CollisionObject:
        kind, q = o["type"], o.get("orientation", {})
        if kind == "box":
            geometry = fcl.Box(*o["size"])
        elif kind == "sphere":
            geometry = fcl.Sphere(o["radius"])
        elif kind == "cylinder":
            geometry = fcl.Cylinder(o["radius"], o["length"])
        elif kind == "capsule":
            geometry = fcl.Capsule(o["radius"], o["length"])
        elif "data" in o:     # a mesh file, read here by trimesh
            mesh = trimesh.load(io.BytesIO(base64.b64decode(o["data"])), file_type=o["format"], force="mesh")
            geometry = _bvh(mesh.vertices * o.get("scale", 1.0), mesh.faces)
        else:
            geometry = _bvh(np.asarray(o["vertices"], float) * o.get("scale", 1.0), o["faces"])
        R = _rotation(q.get("w", 1.0), q.get("x", 0.0), q.get("y", 0.0), q.get("z", 0.0))
        return fcl.CollisionObject(geometry, fcl.Transform(R, np.asarray(o.get("position", (0, 0, 0)), float)))

    def judge(self, q: np.ndarray, scene: dict | None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(TCP transforms, self-collision flags, env-collision flags or None) of configurations q."""
        fk = self.chain.forward_kinematics(torch.as_tensor(q, dtype=torch.float64))
        frames = {name: fk[name].get_matrix().numpy() for name in self.links + ["panda_hand_tcp"]}
        obstacles = [self.obstacle(o) for o in scene["obstacles"]] if scene is not None else None

        def collide(a, b) -> bool:
            return fcl.collide(a, b, fcl.CollisionRequest(), fcl.CollisionResult()) > 0
        self_flags, env_flags = [], []
        for k in range(len(q)):
            placed = [fcl.CollisionObject(self.meshes[n], fcl.Transform(frames[n][k, :3, :3], frames[n][k, :3, 3]))
                      for n in self.links]
            self_flags.append(any(collide(placed[a], placed[b]) for a, b in self.pairs))
            if obstacles is not None:
                env_flags.append(any(collide(placed[i], o) for i in self.env_links for o in obstacles))
        return frames["panda_hand_tcp"], np.array(self_flags, bool), \
            None if obstacles is None else np.array(env_flags, bool)


@pytest.fixture(scope="module")
def oracle() -> Oracle:
    return Oracle()


def _random_scene(rng: np.random.Generator, near: np.ndarray) -> dict:
    """A table and one rotated obstacle of every kind (meshes inline and as a scaled STL file),
    each 10-30 cm from one of the points
    ``near`` (where the solutions pass: many of them near contact)."""
    obstacles = [{"type": "box", "size": [1.6, 1.4, 0.05], "position": [0.2, 0.0, -0.026]}]
    for kind in ("box", "sphere", "cylinder", "capsule", "mesh", "stl", str(rng.choice(["box", "cylinder"]))):
        offset = rng.normal(size=3)
        p = (near[rng.integers(len(near))] + rng.uniform(0.1, 0.3) * offset / np.linalg.norm(offset)).tolist()
        w, x, y, z = (lambda v: v / np.linalg.norm(v))(rng.normal(size=4)).tolist()
        o = {"type": kind, "position": p, "orientation": {"w": w, "x": x, "y": y, "z": z}}
        if kind == "box":
            o["size"] = rng.uniform(0.03, 0.2, 3).tolist()
        elif kind == "sphere":
            o["radius"] = float(rng.uniform(0.03, 0.1))
        elif kind in ("cylinder", "capsule"):
            o["radius"], o["length"] = float(rng.uniform(0.02, 0.06)), float(rng.uniform(0.1, 0.3))
        elif kind == "mesh":
            mesh = trimesh.creation.icosphere(1, float(rng.uniform(0.04, 0.1)))
            o["vertices"], o["faces"] = mesh.vertices.tolist(), mesh.faces.tolist()
        else:   # a scaled STL file
            mesh = trimesh.creation.box(rng.uniform(0.03, 0.1, 3))
            o.update(type="mesh", data=base64.b64encode(mesh.export(file_type="stl")).decode(), format="stl",
                     scale=float(rng.uniform(0.5, 2.0)))
        obstacles.append(o)
    return {"obstacles": obstacles}


def _quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation matrix (Shepperd's method: the largest diagonal term first)."""
    trace = np.trace(R)
    if trace > 0:
        s = 2 * math.sqrt(trace + 1)
        return s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    i = int(np.argmax(np.diag(R)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2 * math.sqrt(1 + R[i, i] - R[j, j] - R[k, k])
    v = [0.0, 0.0, 0.0]
    v[i], v[j], v[k] = s / 4, (R[j, i] + R[i, j]) / s, (R[k, i] + R[i, k]) / s
    return (R[k, j] - R[j, k]) / s, *v


def _target(oracle: Oracle, rng: np.random.Generator) -> tuple[np.ndarray, dict, np.ndarray]:
    """The TCP pose of a random configuration whose TCP is above the table, and the origins of
    that configuration's links 3 and 4 (the elbow: it moves along the target's self-motion, so
    obstacles near it block part of the solution set)."""
    while True:
        q = PANDA.sample_configurations(1, rng)
        T = oracle.judge(q, None)[0][0]
        if T[2, 3] > 0.1:
            break
    fk = oracle.chain.forward_kinematics(torch.as_tensor(q, dtype=torch.float64))
    near = np.array([fk[f"panda_link{i}"].get_matrix().numpy()[0, :3, 3] for i in (3, 4)])
    w, x, y, z = _quaternion(T[:3, :3])
    return T, {"position": T[:3, 3].tolist(), "orientation": {"w": w, "x": x, "y": y, "z": z}}, near


MODES = {
    "map mode": {"collision_free_only": True, "refine": True, "verify": True},
    "verify every sample": {"refine": True, "verify": True},
    "map mode inside a margin": {"collision_free_only": True, "refine": True, "verify": True,
                                 "joint_limit_margin": 0.1},
}


@pytest.mark.parametrize("mode", MODES)
def test_every_returned_configuration_is_what_an_independent_oracle_says(engine, images, oracle, mode):
    from viik.ik.closed_form import analytic_ik

    rng = np.random.default_rng(sorted(MODES).index(mode))
    margin = MODES[mode].get("joint_limit_margin", 0.0)
    judged = 0
    for _ in range(SCENES):
        T, pose, near = _target(oracle, rng)
        scene = _random_scene(rng, near)
        r = call(engine, "POST", "/solve", json={"images": images, "poses": [pose], "num_solutions": 40,
                                                  "seed": int(rng.integers(1000)), "scene": scene, **MODES[mode]})
        assert r.status_code == 200, r.text
        result = r.json()["results"][0]
        q = np.asarray(result["configurations"], float).reshape(-1, 7)
        valid = np.asarray(result["valid"], bool)
        assert result["found"] == valid.sum()
        if len(q):
            tcp, self_flags, env_flags = oracle.judge(q, scene)
            position = np.linalg.norm(tcp[:, :3, 3] - T[:3, 3], axis=1)
            angle = np.arccos(np.clip((np.einsum("kij,ij->k", tcp[:, :3, :3], T[:3, :3]) - 1) / 2, -1, 1))
            inside = ((q >= PANDA.lower + margin - 1e-9) & (q <= PANDA.upper - margin + 1e-9)).all(axis=1)
            expected = (position <= POSITION_TOLERANCE_M + 1e-7) & (angle <= ANGLE_TOLERANCE_RAD + 1e-7) & \
                ~self_flags & ~env_flags & inside
            np.testing.assert_array_equal(valid, expected)
            np.testing.assert_array_equal(result["self_collision"], self_flags)
            np.testing.assert_array_equal(result["env_collision"], env_flags)
            judged += len(q)
        if MODES[mode].get("collision_free_only"):
            assert valid.all()
            if result["found"] < 40:
                # Short: the oracle must find no free solution among closed-form candidates.
                candidates, ok = analytic_ik(np.broadcast_to(T, (150, 4, 4)), rng.uniform(PANDA.lower[6],
                                                                                          PANDA.upper[6], 150))
                candidates = candidates[ok]
                candidates = candidates[((candidates >= PANDA.lower + margin) &
                                         (candidates <= PANDA.upper - margin)).all(axis=1)][:200]
                if len(candidates):
                    _, s, e = oracle.judge(candidates, scene)
                    assert (s | e).all(), f"{result['found']} found, but the oracle finds free solutions"
    assert judged >= 40
