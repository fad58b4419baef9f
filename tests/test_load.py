"""The load script's short mode: every request answered or shed (503), never another 5xx,
and the health probe answered throughout."""

import json

from bench.load import main


def test_short_load_has_no_failures(tiny_model_dir, tmp_path):
    out = tmp_path / "load.json"
    assert main(["--short", "--model", str(tiny_model_dir), "--solutions", "50", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["failures"] == 0
    for row in list(report["levels"].values()) + [report["overload"]]:
        assert row["answered"] > 0 and not row["other"]
        assert row["healthz_p99_ms"] is not None and row["healthz_p99_ms"] < 1000
