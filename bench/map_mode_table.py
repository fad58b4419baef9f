"""docs/benchmarks.md's tables from bench.map_mode's JSON (median per scene and K).

Run: ``python -m bench.map_mode_table docs/benchmarks.json`` (or docs/benchmarks-hard.json).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def table(path: Path) -> str:
    summary = json.loads(path.read_text())["summary"]
    lines = ["| scene | K | (a) viik, HTTP | (a) full response | (b) closed form + FCL | (b2) (b), 2 check processes "
             "| (b3) (b2) + self screen | (c) TRAC-IK + FCL "
             "| (c) / (a) | (b) / (a) | (b2) / (a) | (b3) / (a) | coverage (a) / (b) / (b3) / (c) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for scene, by_k in summary.items():
        for k, r in by_k.items():
            coverage = (f"{r['viik_coverage_pct']:.0f} % / {r['closed_form_coverage_pct']:.0f} % / "
                        f"{r['screened_coverage_pct']:.0f} % / {r['trac_ik_coverage_pct']:.0f} %") \
                if "viik_coverage_pct" in r else ""
            a = r["viik_ms"]
            full = f"{r['viik_full_ms']:.1f} ms" if "viik_full_ms" in r else ""
            lines.append(f"| {scene} | {k} | {a:.1f} ms | {full} | {r['closed_form_ms']:.1f} ms "
                         f"| {r['closed_form_pool_ms']:.1f} ms "
                         f"| {r['screened_pool_ms']:.1f} ms | {r['trac_ik_ms']:.1f} ms | {r['trac_ik_ms'] / a:.1f}x "
                         f"| {r['closed_form_ms'] / a:.2f}x | {r['closed_form_pool_ms'] / a:.2f}x "
                         f"| {r['screened_pool_ms'] / a:.2f}x | {coverage} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(table(Path(sys.argv[1])))
