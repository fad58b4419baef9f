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


def test_make_field_train_is_the_shipped_fields_recipe():
    ckpt = torch.load(REPO / SHIPPED / "field-checkpoint.pt", map_location="cpu", weights_only=False)
    config = ckpt["train_config"]
    line = next(x for x in _dry_run("field-train").splitlines() if " field train " in x)
    flags = _flags(line)
    for name in ("data", "out", "total_steps", "validate_every"):
        assert flags[name] == str(config[name]), (name, flags[name], config[name])
    assert float(flags["minutes"]) == config["minutes"]
    assert float(flags.get("lr", 1.5e-3)) == config["lr"]
    assert flags["init_from"] == f"{SHIPPED}/base-field-checkpoint.pt" and config["init_from"].endswith(
        "base-field-checkpoint.pt")
    data_line = next(x for x in _dry_run("field-data").splitlines() if " field data " in x)
    assert _flags(data_line)["out"] == config["data"]
    assert f"--field-checkpoint {config['out']}/field-checkpoint.pt" in _dry_run("export")
    # the margin's calibration workcells stayed out of training
    from viik.training.field_data import CALIBRATION_SEEDS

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
