"""The image pathway's cost per new image set: PNG decode, resampling and the encoder.

Four views of env-1 from the default rig (128 x 128) and four from a random rig of the
envelope at 640 x 480, through what the service runs on a cache miss
(:func:`viik.inference.images.decode_views`, then :meth:`viik.inference.engine.Engine.encode_images`),
with onnxruntime on the given threads; the median of ``--repeats`` runs after a warm-up.

Run: ``python -m bench.image_pathway [--model DIR] [--threads 2] [--json docs/bench/image-pathway.json]``.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np
from PIL import Image

from viik.inference.engine import Engine
from viik.inference.images import decode_views
from viik.robot import PANDA
from viik.scenes import load_scene
from viik.vision.render import render_views
from viik.vision.rig import DEFAULT_RIG, RigEnvelope, sample_rig


def _png(image: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")
    return buffer.getvalue()


def measure(engine: Engine, rig, repeats: int) -> dict:
    views = render_views(load_scene("env-1"), np.zeros(7), rig, robot=PANDA)
    files = {name: _png(image) for name, image in views.items()}
    decode, encode = [], []
    for i in range(repeats + 1):
        t0 = time.perf_counter()
        images = decode_views(files, rig)
        t1 = time.perf_counter()
        engine.encode_images(images, rig)
        t2 = time.perf_counter()
        if i:                      # the first run warms onnxruntime up
            decode.append(1000 * (t1 - t0))
            encode.append(1000 * (t2 - t1))
    return {"views": len(rig.views), "size": [rig.views[0].width, rig.views[0].height],
            "decode_ms_p50": statistics.median(decode), "encode_ms_p50": statistics.median(encode),
            "total_ms_p50": statistics.median(d + e for d, e in zip(decode, encode))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default=None, help="model directory (default: the shipped model)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    from viik.shipped_models import DEFAULT_MODEL_DIR

    engine = Engine(Path(args.model) if args.model else DEFAULT_MODEL_DIR, threads=args.threads, check_processes=1)
    large = sample_rig(np.random.default_rng(5), 4, RigEnvelope(resolutions=((640, 480),)))
    rows = {"default rig, 4 x 128x128": measure(engine, DEFAULT_RIG, args.repeats),
            "random rig, 4 x 640x480": measure(engine, large, args.repeats)}
    engine.checks.close()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    result = {"date": time.strftime("%Y-%m-%d"), "commit": commit, "machine": f"{platform.machine()}, "
              f"{os.cpu_count()} CPUs", "threads": args.threads, "model": engine.model_id, "rows": rows}
    for name, row in rows.items():
        print(f"{name}: decode {row['decode_ms_p50']:.1f} ms, encode {row['encode_ms_p50']:.1f} ms, "
              f"total {row['total_ms_p50']:.1f} ms (p50 of {args.repeats})")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
