"""Collision-check speed: per configuration on one core, labels per second on two, and the
free mask on what map mode checks (1000 exact solutions of one target, env-5).

Run: ``make bench`` or ``python -m bench.collision [--n 20000] [--label-n 100000]``.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=20000, help="configurations for the single-core timings")
    parser.add_argument("--label-n", type=int, default=100000, help="configurations for the 2-process label run")
    parser.add_argument("--scene", default="env-1")
    parser.add_argument("--json", default=None, help="also write the figures to this file")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    from viik.collision import CollisionChecker, sdf
    from viik.inference.check_pool import CheckPool
    from viik.robot import PANDA, sphere_kernels
    from viik.scenes import Box, Scene, load_scene

    q = PANDA.sample_configurations(args.n, 0)
    # Compiled (or loaded from numba's cache) before any timing, as the service's warm-up does.
    sphere_kernels.warm_up()
    sdf.warm_up()
    CollisionChecker(None, robot=PANDA).link_transforms(q[:2])
    rng = np.random.default_rng(1)
    # Ten obstacles: the table top and nine boxes in the workspace.
    table = Box(size=(1.8, 1.8, 0.05), position=(0.3, 0.0, -0.025))
    ten = Scene(name="ten-obstacles", obstacles=[table] + [_box(rng) for _ in range(9)])
    rows = {}
    for name, scene in (("ten_obstacles", ten), (args.scene, load_scene(args.scene))):
        checker = CollisionChecker(scene, robot=PANDA)
        t0 = time.perf_counter()
        transforms = checker.link_transforms(q)
        t_fk = time.perf_counter() - t0
        t0 = time.perf_counter()
        self_flags = checker.self_collision_from_transforms(transforms, q)
        t_self = time.perf_counter() - t0
        t0 = time.perf_counter()
        env_flags = checker.env_collision_from_transforms(transforms)
        t_env = time.perf_counter() - t0
        t0 = time.perf_counter()
        free = checker.free(q)          # FK included: the free-or-not path map mode uses
        t_free = time.perf_counter() - t0
        assert np.array_equal(free, ~self_flags & ~env_flags)
        rows[name] = {
            "obstacles": len(scene.obstacles),
            "fk_ms_per_config": 1000 * t_fk / len(q),
            "self_ms_per_config": 1000 * t_self / len(q),
            "env_ms_per_config": 1000 * t_env / len(q),
            "self_plus_env_ms_per_config": 1000 * (t_self + t_env) / len(q),
            "free_mask_ms_per_config": 1000 * t_free / len(q),
            "self_collision_rate": float(self_flags.mean()),
            "env_collision_rate": float(env_flags.mean()),
        }
    # What map mode checks: exact solutions of one target each (bench.map_mode's targets in
    # env-5, 1000 closed-form solutions at uniform q7 per target), the free mask per 1000.
    from bench.map_mode import _targets
    from viik.ik.analytic_ik import uniform_solutions

    env5 = load_scene("env-5")
    checker = CollisionChecker(env5, robot=PANDA)
    for label, hard in (("env-5 random targets", False), ("env-5 hard targets", True)):
        _, targets = _targets(env5, 5, hard, np.random.default_rng(0))
        solutions = [uniform_solutions(T, 1000, np.random.default_rng(1)) for T in targets]
        for s in solutions:
            checker.free(s)                        # warm: the distance bound is built
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            for s in solutions:
                checker.free(s)
            times.append((time.perf_counter() - t0) / len(solutions))
        rows[label] = {"targets": len(targets), "solutions_per_target": 1000,
                       "free_mask_ms_per_1000": 1000 * float(np.median(times))}
    q_big = PANDA.sample_configurations(args.label_n, 2)
    pool, scene = CheckPool(processes=2), load_scene(args.scene)
    try:
        pool.check(q_big[:4000], scene, env=True, robot=PANDA)  # start-up outside the timing
        t0 = time.perf_counter()
        pool.check(q_big, scene, env=True, robot=PANDA)
        t_label = time.perf_counter() - t0
    finally:
        pool.close()
    rows["labelling"] = {"configurations": args.label_n, "processes": 2, "scene": args.scene,
                         "seconds": t_label, "labels_per_second": args.label_n / t_label}
    print(f"{'scene':14} {'obst':>4} {'FK ms':>7} {'self ms':>8} {'env ms':>8} {'self+env ms':>12} {'free ms':>8}"
          "  (per configuration, 1 core)")
    for name, r in rows.items():
        if name == "labelling" or "targets" in name:
            continue
        print(f"{name:14} {r['obstacles']:>4} {r['fk_ms_per_config']:>7.4f} {r['self_ms_per_config']:>8.4f} "
              f"{r['env_ms_per_config']:>8.4f} {r['self_plus_env_ms_per_config']:>12.4f} {r['free_mask_ms_per_config']:>8.4f}")
    for name, r in rows.items():
        if "targets" in name:
            print(f"{name}: free mask {r['free_mask_ms_per_1000']:.1f} ms per 1000 solutions of one target (1 core)")
    lab = rows["labelling"]
    print(f"labels (FK + self + env, {lab['scene']}): {lab['labels_per_second']:.0f} configurations/s on 2 processes "
          f"({lab['configurations']} in {lab['seconds']:.1f} s)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


def _box(rng):
    from viik.scenes import Box

    return Box(size=tuple(rng.uniform(0.05, 0.25, 3)), position=(rng.uniform(0.25, 0.8), rng.uniform(-0.5, 0.5),
                                                                 rng.uniform(0.05, 0.9)))


if __name__ == "__main__":
    raise SystemExit(main())
