"""The scene field's trainer on two CPU processes (torchrun, gloo DDP) against one process
at the same global batch: the same losses step by step (within float summation order),
checkpoints of the same shapes and values, and a two-process run resumes where it stopped.

Every process draws the same global batch from the same random stream and DDP averages the
gradients of the halves (viik.training.loop), so a two-process step is the one-process step;
the tolerance covers only the order in which gloo sums."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from viik.training.field_data import FieldDataSpec, generate_field_data

TINY = json.dumps({"width": 8, "view_features": 8, "hidden": 32, "frequencies": 2})
#: relative difference allowed between the one- and two-process losses of a step
LOSS_RTOL = 1e-4


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ddp-data")
    spec = FieldDataSpec(scenes=3, builtin_image_sets=0, image_sets=2, points=256, n_labels=50, scenes_per_shard=3,
                         processes=1, image_size=64)
    generate_field_data(out, spec, log=lambda *_: None)
    return out


def _train(data: Path, out: Path, processes: int, steps: int) -> list[dict]:
    args = ["field", "train", "--data", str(data), "--out", str(out), "--total-steps", str(steps), "--sets", "4",
            "--points", "128", "--threads", "1", "--model", TINY, "--val-scenes", "0", "--log-every", "1",
            "--warmup-steps", "2", "--lr", "3e-3"]
    if processes == 1:
        command = [sys.executable, "-m", "viik.cli", *args]
    else:
        torchrun = shutil.which("torchrun", path=str(Path(sys.executable).parent))
        assert torchrun, "torchrun (torch's launcher) is not beside this Python"
        command = [torchrun, "--standalone", f"--nproc-per-node={processes}", "-m", "viik.cli", *args]
    run = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    lines = [json.loads(x) for x in run.stdout.splitlines() if x.startswith('{"step"') and '"loss"' in x]
    assert len(lines) >= 1, run.stdout[-2000:]
    return lines


def test_two_processes_train_as_one_process_does_at_the_same_global_batch(data, tmp_path):
    one = _train(data, tmp_path / "one", 1, 8)
    two = _train(data, tmp_path / "two", 2, 8)
    assert [x["step"] for x in one] == [x["step"] for x in two] == list(range(1, 9))
    for a, b in zip(one, two):
        assert abs(a["loss"] - b["loss"]) <= LOSS_RTOL * abs(a["loss"]), (a, b)
    # A different global batch is visibly different: the check above can fail.
    assert any(abs(a["loss"] - b["loss"]) > 1e-3 * abs(a["loss"]) for a, b in zip(one[1:], one[:-1]))
    c1 = torch.load(tmp_path / "one" / "field-checkpoint.pt", map_location="cpu", weights_only=False)
    c2 = torch.load(tmp_path / "two" / "field-checkpoint.pt", map_location="cpu", weights_only=False)
    assert c1["step"] == c2["step"] == 8 and (c1["processes"], c2["processes"]) == (1, 2)
    assert c1["model"].keys() == c2["model"].keys()
    for name, value in c1["model"].items():
        assert c2["model"][name].shape == value.shape, name
        torch.testing.assert_close(c2["model"][name], value, rtol=1e-3, atol=1e-4)

    # Resumable: the two-process run continues from its checkpoint to step 12, as the one-process run does.
    more_one = _train(data, tmp_path / "one", 1, 12)
    more_two = _train(data, tmp_path / "two", 2, 12)
    assert [x["step"] for x in more_two] == [9, 10, 11, 12]
    for a, b in zip(more_one, more_two):
        assert abs(a["loss"] - b["loss"]) <= 10 * LOSS_RTOL * abs(a["loss"]), (a, b)
    assert torch.load(tmp_path / "two" / "field-checkpoint.pt", map_location="cpu", weights_only=False)["step"] == 12


def test_a_global_batch_that_does_not_split_is_refused(data, tmp_path):
    from viik.training.loop import Shard

    with pytest.raises(ValueError, match="does not split"):
        Shard(rank=0, world=3).take(torch.zeros(4))
