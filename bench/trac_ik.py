"""The classical route, side by side: TRAC-IK repeated for 1000 solutions + FCL checks,
against viik (sample + closed-form refine + FCL verify) for the same target poses.

TRAC-IK (pytracik): Speed mode, 5 ms timeout, eps 1e-3, one random seed per solution.
Run: ``python -m bench.trac_ik [--model DIR] [--poses 3]``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from pathlib import Path

import numpy as np
import torch


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--model", default=None)
    parser.add_argument("--scene", default="env-3")
    parser.add_argument("--poses", type=int, default=3)
    parser.add_argument("--solutions", type=int, default=1000)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    import pytracik

    from viik.collision import free_configurations
    from viik.ik.refine import refine_samples
    from viik.inference.engine import Engine
    from viik.inference.verify import verify_configurations
    from viik.robot import PANDA, URDF_PATH
    from viik.robot.geometry import matrix_to_quaternion
    from viik.scenes import load_scene
    from viik.shipped_models import DEFAULT_MODEL_DIR
    from viik.vision.render import SceneRenderer, stack_views

    scene = load_scene(args.scene)
    rng = np.random.default_rng(0)
    targets = PANDA.tcp_transform(free_configurations(scene, args.poses, rng, robot=PANDA))

    solver = pytracik.TRAC_IK("panda_link0", "panda_hand_tcp", URDF_PATH.read_text(), 0.005, 1e-3,
                              pytracik.SolveType.Speed)
    engine = Engine(Path(args.model) if args.model else DEFAULT_MODEL_DIR, threads=1, cache_size=4)
    renderer = SceneRenderer(scene, engine.rig, robot=PANDA)
    images = stack_views(renderer.render(PANDA.sample_configurations(1, rng)[0]), engine.rig)
    renderer.close()
    h, _ = engine.encode(images, hashlib.sha256(images.tobytes()).hexdigest())
    rows = []
    for T in targets:
        qw, qx, qy, qz = matrix_to_quaternion(T[None, :3, :3])[0]
        t0 = time.perf_counter()
        found = []
        attempts = 0
        while len(found) < args.solutions and attempts < 5 * args.solutions:
            attempts += 1
            seed = rng.uniform(PANDA.lower, PANDA.upper)
            r = pytracik.ik(solver, seed, T[0, 3], T[1, 3], T[2, 3], qx, qy, qz, qw)
            if r[0] >= 0:
                found.append(r[1:])
        t_ik = time.perf_counter() - t0
        t0 = time.perf_counter()
        verify_configurations(np.array(found), T, scene, robot=PANDA)
        t_check = time.perf_counter() - t0
        t0 = time.perf_counter()
        q, _, _ = engine.sample(h, T, args.solutions, rng)
        t_sample = time.perf_counter() - t0
        t0 = time.perf_counter()
        refined = refine_samples(q, T, robot=PANDA)
        t_refine = time.perf_counter() - t0
        t0 = time.perf_counter()
        verify_configurations(refined.q, T, scene, robot=PANDA)
        t_verify = time.perf_counter() - t0
        rows.append({"trac_ik_s": t_ik, "trac_ik_found": len(found), "fcl_s": t_check,
                     "classical_total_s": t_ik + t_check, "viik_sample_s": t_sample, "viik_refine_s": t_refine,
                     "viik_verify_s": t_verify, "viik_total_s": t_sample + t_refine + t_verify,
                     "viik_converged": float(refined.converged.mean())})
    mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    print(f"{args.solutions} solutions per pose, {args.poses} poses, {args.scene}, 1 thread:")
    print(f"  TRAC-IK x{args.solutions} {mean['trac_ik_s']:.2f} s + FCL {mean['fcl_s']:.2f} s = "
          f"{mean['classical_total_s']:.2f} s  ({mean['trac_ik_found']:.0f} found)")
    print(f"  viik sample {1000 * mean['viik_sample_s']:.0f} ms + refine {1000 * mean['viik_refine_s']:.0f} ms + "
          f"verify {1000 * mean['viik_verify_s']:.0f} ms = {mean['viik_total_s']:.2f} s "
          f"({100 * mean['viik_converged']:.1f} % within 0.1 mm / 0.05°)")
    print(f"  speed-up {mean['classical_total_s'] / mean['viik_total_s']:.1f}x")
    if args.json:
        Path(args.json).write_text(json.dumps({"poses": rows, "mean": mean}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
