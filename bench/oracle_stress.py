"""Map mode against an independent oracle, on random workcells, for as long as asked.

Each request: a random target (the TCP pose of a random configuration above the table) in a
random workcell built around it (a table and one rotated obstacle of every kind, 10-30 cm
from the elbow: many solutions near contact), ``Engine.solve`` in map mode with a random
need (1, 7, 64 or 300 goals; 1, 7, 64 or 200 for each of 2-7 poses with ``--many``, one of
them sometimes 3 m away), a random joint-limit margin (0 or 0.1 rad), a deadline on 40 % of
them (5-80 ms) and scores on or off. Every answer is judged by the oracle of
``tests/test_independent_oracle.py`` (pytorch-kinematics FK from the URDF, the link meshes
from their files, the obstacles built by python-fcl from the scene JSON: nothing of viik's
own checks), on up to 40 goals a result:

- every goal exact (1 mm / 0.5 deg), inside the margin, free of self- and environment
  collision; ``found`` = the valid count; no configuration twice;
- ``ok`` exactly when the need is met, ``deadline`` only with a deadline, ``unreachable``
  only where the closed form finds no solution at 400 random q7, ``partial`` with none found
  only where the oracle finds every one of up to 100 closed-form candidates in collision.

``--verify-every-sample``: refine + verify without ``collision_free_only`` (every sample returned,
each one's ``valid`` and collision flags judged by the oracle, no configuration twice).

Run: ``python -m bench.oracle_stress [--seconds 240] [--seed 7] [--many] [--verify-every-sample]`` (not in ``make
bench``: it measures no time). Any disagreement raises, naming what was wrong.
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from pathlib import Path

import numpy as np

from viik.inference.solve_options import SolveOptions

ROOT = Path(__file__).resolve().parents[1]


def _oracle_valid(oracle, T: np.ndarray, q: np.ndarray, scene: dict,
                  margin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The oracle's (valid, self_collision, env_collision) of q (N, 7): valid is within 1 mm /
    0.5 deg of T, inside the joint-limit margin and free of both."""
    from viik.robot import PANDA

    tcp, self_flags, env_flags = oracle.judge(q, scene)
    position = np.linalg.norm(tcp[:, :3, 3] - T[:3, 3], axis=1)
    angle = np.arccos(np.clip((np.einsum("kij,ij->k", tcp[:, :3, :3], T[:3, :3]) - 1) / 2, -1, 1))
    inside = ((q >= PANDA.lower + margin - 1e-9) & (q <= PANDA.upper - margin + 1e-9)).all(axis=1)
    valid = (position <= 1e-3 + 1e-7) & (angle <= np.radians(0.5) + 1e-7) & ~self_flags & ~env_flags & inside
    return valid, self_flags, env_flags


def _judge(oracle, T: np.ndarray, q: np.ndarray, scene: dict, margin: float) -> None:
    bad = ~_oracle_valid(oracle, T, q, scene, margin)[0]
    if bad.any():
        raise AssertionError(f"the oracle disagrees on {int(bad.sum())} of {len(q)} goals (margin {margin})")


def _judge_every_sample(oracle, T: np.ndarray, res, scene: dict, margin: float, k: int, rng, where: str) -> int:
    """Without ``collision_free_only`` every sample comes back: up to 40 of them judged, each
    one's ``valid``, ``self_collision`` and ``env_collision`` against the oracle's; ``found``
    the valid count, ``ok`` exactly when all k are valid, no configuration twice. The judged count."""
    q = res.configurations
    assert res.found == int(res.valid.sum()) and len(q) <= k, where
    assert (res.status == "ok") == (res.found == k), where
    if res.status == "unreachable":
        return 0
    assert len(q) == k, where
    assert len({row.tobytes() for row in q}) == len(q), f"{where}: a configuration twice"
    rows = np.arange(len(q)) if len(q) <= 40 else rng.choice(len(q), 40, replace=False)
    expected, self_flags, env_flags = _oracle_valid(oracle, T, q[rows], scene, margin)
    for name, ours, theirs in (("valid", res.valid[rows], expected), ("self_collision", res.self_collision[rows],
                               self_flags), ("env_collision", res.env_collision[rows], env_flags)):
        if not np.array_equal(np.asarray(ours, bool), theirs):
            raise AssertionError(f"{where}: the oracle disagrees on {name} of {int((ours != theirs).sum())} samples")
    return len(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=240.0)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--many", action="store_true", help="2-7 poses a request (the batched path)")
    parser.add_argument("--verify-every-sample", action="store_true",
                        help="refine + verify without collision_free_only: every sample returned, each flag judged")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from tests.test_independent_oracle import Oracle, _random_scene, _target
    from viik.ik.closed_form import analytic_ik
    from viik.inference import Engine
    from viik.robot import PANDA
    from viik.scenes import Scene
    from viik.shipped_models import DEFAULT_MODEL_DIR

    engine = Engine(DEFAULT_MODEL_DIR, threads=2, check_processes=2)
    engine.warm_up()
    code = engine.encode_images(np.random.default_rng(0).integers(0, 255, (4, 3, 128, 128), dtype=np.uint8))
    oracle = Oracle()
    rng = np.random.default_rng(args.seed)
    statuses: collections.Counter = collections.Counter()
    requests = judged = 0
    far = np.eye(4)
    far[:3, 3] = [3.0, 0.0, 0.5]
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        T, _, near = _target(oracle, rng)
        scene = _random_scene(rng, near)
        targets = [T]
        if args.many:
            targets += [_target(oracle, rng)[0] for _ in range(int(rng.integers(1, 6)))]
            if rng.random() < 0.2:
                targets.append(far)
        k = int(rng.choice([1, 7, 64, 200 if args.many else 300]))
        margin = 0.0 if args.many else float(rng.choice([0.0, 0.0, 0.1]))
        deadline = None if rng.random() < 0.6 else time.monotonic() + float(rng.choice([0.005, 0.015, 0.04, 0.08]))
        cfo = not args.verify_every_sample
        results, _ = engine.solve(code, targets, SolveOptions(n=k, refine=True, verify=True,
                                                              scene=Scene.model_validate(scene),
                                                              seed=int(rng.integers(1000)), collision_free_only=cfo,
                                                              deadline=deadline if cfo else None,
                                                              joint_limit_margin=margin,
                                                              scores=bool(rng.random() < 0.5) if cfo else True))
        requests += 1
        if not cfo:
            for target, res in zip(targets, results):
                statuses[res.status] += 1
                judged += _judge_every_sample(oracle, target, res, scene, margin, k, rng,
                                              f"request {requests}, {res.status}, {res.found} of {k}")
            continue
        for target, res in zip(targets, results):
            statuses[res.status] += 1
            q = res.configurations
            where = f"request {requests}, {res.status}, {res.found} of {k}"
            assert res.found == int(res.valid.sum()) and res.valid.all() and len(q) <= k, where
            assert len({row.tobytes() for row in q}) == len(q), f"{where}: a configuration twice"
            assert (res.status == "ok") == (res.found == k), where
            assert res.status != "deadline" or deadline is not None, where
            if len(q):
                _judge(oracle, target, q if len(q) <= 40 else q[rng.choice(len(q), 40, replace=False)], scene, margin)
                judged += min(len(q), 40)
            if res.status == "unreachable":
                _, ok = analytic_ik(np.broadcast_to(target, (400, 4, 4)), rng.uniform(PANDA.lower[6], PANDA.upper[6],
                                                                                       400))
                assert not ok.any(), f"{where}: the closed form finds solutions"
            elif res.status == "partial" and res.found == 0 and margin == 0:
                candidates, ok = analytic_ik(np.broadcast_to(target, (200, 4, 4)),
                                             rng.uniform(PANDA.lower[6], PANDA.upper[6], 200))
                candidates = candidates[ok][:100]
                if len(candidates):
                    _, self_flags, env_flags = oracle.judge(candidates, scene)
                    assert (self_flags | env_flags).all(), f"{where}: the oracle finds free solutions"
    engine.checks.close()
    print(f"{requests} requests, {sum(statuses.values())} results {dict(statuses)}, {judged} goals judged by the "
          "oracle: no disagreement")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
