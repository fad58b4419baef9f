"""`make train` and `make export` reproduce the shipped model's recipe into runs/ and a new
model folder; only `make promote` touches the shipped model."""

import re
import subprocess

import pytest
import torch

from tests.conftest import REPO

SHIPPED = "models/viik-panda-default"


def _dry_run(*targets: str) -> str:
    # -n prints the recipes without running them; the install stamp is taken as made.
    r = subprocess.run(["make", "-n", "-o", "install", *targets], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout.replace("\\\n", " ")


def _flags(command: str) -> dict[str, str]:
    return {name.replace("-", "_"): value for name, value in re.findall(r"--([a-z][a-z-]*)\s+([^\s-][^\s]*)", command)}


def test_make_train_is_the_shipped_base_flows_recipe():
    config = torch.load(REPO / SHIPPED / "base-flow-checkpoint.pt", map_location="cpu", weights_only=False)["train_config"]
    line = next(x for x in _dry_run("train").splitlines() if " train " in x)
    flags = _flags(line)
    for name in ("data", "out", "batch", "total_steps", "validate_every"):
        assert flags[name] == str(config[name]), (name, flags[name], config[name])
    assert float(flags["minutes"]) == config["minutes"] and float(flags["lr"]) == config["lr"]


def test_make_field_train_8000_is_the_shipped_fields_recipe():
    ckpt = torch.load(REPO / SHIPPED / "field-checkpoint.pt", map_location="cpu", weights_only=False)
    config = ckpt["train_config"]
    lines = _dry_run("field-train-8000").splitlines()
    # resumed from the third stage, whose own recipe is `make field-train-4000` (itself resumed
    # from `make field-train-2000`, resumed from `make field-train`)
    assert any("cp runs/field-4000/field-checkpoint.pt runs/field-8000/" in x for x in lines)
    flags = _flags(next(x for x in lines if " field train " in x))
    for name in ("data", "out", "total_steps"):
        assert flags[name] == str(config[name]), (name, flags[name], config[name])
    assert float(flags["minutes"]) == config["minutes"] and float(flags["lr"]) == config["lr"]
    assert ckpt["step"] == config["total_steps"], "the shipped field ended its schedule"
    for stage, copies in (("field-train", None), ("field-train-2000", "runs/field/"),
                          ("field-train-4000", "runs/field-2000/")):
        recipe = _dry_run(stage).splitlines()
        earlier = _flags(next(x for x in recipe if " field train " in x))
        # its last validation (every validate_every steps, 1000 by default) is in the history
        end, every = int(earlier["total_steps"]), int(earlier.get("validate_every", 1000))
        assert any(end - every < h["step"] <= end for h in ckpt["history"]), f"no {stage} stage in its history"
        if copies:
            assert any(f"cp {copies}field-checkpoint.pt" in x for x in recipe), f"{stage} does not resume {copies}"
    assert f"--field-checkpoint {config['out']}/field-checkpoint.pt" in _dry_run("export")
    # the margin's calibration workcells stayed out of every stage
    from viik.field_data import CALIBRATION_SEEDS

    assert not set(ckpt["trained_workcells"]) & set(CALIBRATION_SEEDS)


@pytest.mark.parametrize("target", ["train", "condition", "export", "calibrate", "evaluate"])
def test_the_recipe_never_writes_the_shipped_model(target):
    for line in _dry_run(target).splitlines():
        flags = _flags(line)
        for name in ("out", "model"):
            assert not flags.get(name, "").startswith(SHIPPED), f"make {target}: {line}"
        if "--write-card" in line:
            assert not flags["model"].startswith(SHIPPED), f"make {target} would rewrite the shipped card"


def test_promote_is_the_step_that_replaces_it():
    text = _dry_run("promote")
    assert f"runs/model/model.json runs/model/encoder.onnx runs/model/sampler.onnx {SHIPPED}/" in text
