"""deploy/k8s: every manifest validates (offline, strict) against the schemas of a pinned
Kubernetes version with kubernetes-validate, and says what the service needs: probes on the
real endpoints, bounded resources, a non-root read-only container, the key from a Secret, the
settings from a ConfigMap the service accepts, and an Indexed Job whose shards are those of
`viik field data`."""

from __future__ import annotations

import os
import re
import shlex
import subprocess

import kubernetes_validate
import pytest
import yaml

from tests.conftest import REPO
from viik.cli import build_parser
from viik.service.settings import load_settings, unknown_variables

#: The Kubernetes release the manifests are written for (kubernetes-validate carries its schemas).
KUBERNETES = "1.37.0"
K8S = REPO / "deploy" / "k8s"


def _documents() -> list[tuple[str, dict]]:
    docs = []
    for path in sorted(K8S.glob("*.yaml")):
        docs += [(path.name, d) for d in yaml.safe_load_all(path.read_text()) if d]
    return docs


def _one(kind: str, name: str | None = None) -> dict:
    found = [d for _, d in _documents() if d["kind"] == kind and (name is None or d["metadata"]["name"] == name)]
    assert len(found) == 1, f"{kind} {name}: {len(found)} found"
    return found[0]


@pytest.mark.parametrize("name,doc", _documents(), ids=lambda v: v if isinstance(v, str) else v["kind"])
def test_every_manifest_validates_against_the_pinned_kubernetes_schemas(name, doc):
    kubernetes_validate.validate(doc, KUBERNETES, strict=True)


def test_the_validator_rejects_what_kubernetes_would():
    # The check is real: a misspelt field and a wrong type both fail under the same call.
    bad = yaml.safe_load((K8S / "deployment.yaml").read_text())
    bad["spec"]["replicass"] = 2
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(bad, KUBERNETES, strict=True)
    bad = yaml.safe_load((K8S / "deployment.yaml").read_text())
    bad["spec"]["template"]["spec"]["containers"][0]["ports"][0]["containerPort"] = "eight thousand"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(bad, KUBERNETES, strict=True)


def test_the_deployment_probes_bounds_and_locks_down_the_service():
    deployment = _one("Deployment", "viik")
    pod = deployment["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    assert container["startupProbe"]["httpGet"]["path"] == "/v1/readyz"
    assert container["readinessProbe"]["httpGet"]["path"] == "/v1/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/v1/healthz"
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        host = {h["name"]: h["value"] for h in container[probe]["httpGet"]["httpHeaders"]}["Host"]
        allowed = _one("ConfigMap", "viik-settings")["data"]["VIIK_ALLOWED_HOSTS"]
        assert load_settings(allowed_hosts=allowed).host_allowed(host), probe
    assert set(container["resources"]["requests"]) == {"cpu", "memory"} == set(container["resources"]["limits"])
    assert pod["securityContext"]["runAsNonRoot"] is True and pod["securityContext"]["runAsUser"] != 0
    assert container["securityContext"]["readOnlyRootFilesystem"] is True
    assert {"name": "tmp", "mountPath": "/tmp"} in container["volumeMounts"]
    key = next(e for e in container["env"] if e["name"] == "VIIK_API_KEY")
    assert "secretKeyRef" in key["valueFrom"]
    assert container["envFrom"] == [{"configMapRef": {"name": "viik-settings"}}]
    # The grace period covers the drain and the requests in flight after it.
    settings = _one("ConfigMap", "viik-settings")["data"]
    assert pod["terminationGracePeriodSeconds"] > float(settings["VIIK_DRAIN_S"]) + \
        float(settings["VIIK_SHUTDOWN_TIMEOUT_S"])
    # The command is one `viik serve` accepts.
    args = build_parser().parse_args(container["args"][1:])
    assert args.func.__name__ == "cmd_serve" and args.port == container["ports"][0]["containerPort"]


def test_the_configmap_holds_settings_the_service_accepts():
    data = _one("ConfigMap", "viik-settings")["data"]
    assert unknown_variables(data) == []
    env = {k[len("VIIK_"):].lower(): v for k, v in data.items()}
    load_settings(**env)      # raises SettingsError on a bad value


def test_service_autoscaler_and_disruption_budget_select_the_deployment():
    labels = _one("Deployment", "viik")["spec"]["template"]["metadata"]["labels"]
    for service in ("viik", "viik-replicas"):
        assert _one("Service", service)["spec"]["selector"].items() <= labels.items()
    assert _one("PodDisruptionBudget")["spec"]["selector"]["matchLabels"].items() <= labels.items()
    hpa = _one("HorizontalPodAutoscaler")
    assert hpa["spec"]["scaleTargetRef"]["name"] == "viik" and hpa["spec"]["minReplicas"] >= 2
    assert _one("PodDisruptionBudget")["spec"]["minAvailable"] < hpa["spec"]["minReplicas"]


def test_the_indexed_job_makes_each_shard_once_with_the_deterministic_sharding():
    job = _one("Job", "viik-field-data")
    assert job["spec"]["completionMode"] == "Indexed"
    (container,) = job["spec"]["template"]["spec"]["containers"]
    assert container["command"] == ["sh", "-c"]
    script = container["args"][0]
    assert container["securityContext"]["readOnlyRootFilesystem"] is True
    # Expand the shell's arithmetic for a few indices, as sh in the pod would.
    words = {}
    for index in (0, 1, job["spec"]["completions"] - 1):
        out = subprocess.run(["sh", "-c", "printf '%s\\n' " + script.replace("exec ", "", 1)], capture_output=True,
                             text=True, env={**os.environ, "JOB_COMPLETION_INDEX": str(index)}, check=True).stdout
        words[index] = out.split()
    for index, argv in words.items():
        assert argv[:3] == ["viik", "field", "data"]
        args = build_parser().parse_args(argv[1:])
        assert args.shards == 1
        assert args.first_scene == index * args.scenes_per_shard
    # One index per shard: the workcells and the built-in scenes' shard, no more.
    last = build_parser().parse_args(words[job["spec"]["completions"] - 1][1:])
    builtins = 1 if last.builtin_image_sets else 0
    assert job["spec"]["completions"] == -(-last.scenes // last.scenes_per_shard) + builtins
    claim = next(v for v in job["spec"]["template"]["spec"]["volumes"] if v["name"] == "data")
    assert _one("PersistentVolumeClaim", claim["persistentVolumeClaim"]["claimName"])
    assert re.search(r"--out /data/", script) and shlex.split(script)


def test_job_workers_sharing_a_folder_make_the_shards_of_the_whole_dataset(tmp_path):
    """What the Job's pods do, one process per index into one folder: the same shard files as
    one `viik field data` run of the whole dataset (byte for byte)."""
    import numpy as np

    from viik.training.field_data import FieldDataSpec, generate_field_data

    spec = FieldDataSpec(scenes=2, builtin_image_sets=0, image_sets=1, points=64, n_labels=20, seed=0, processes=1,
                         scenes_per_shard=1, default_rig_fraction=0.5, image_size=32)
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    generate_field_data(whole, spec, log=lambda *_: None)
    for index in (1, 0):                       # any order, as pods finish
        generate_field_data(parts, spec, log=lambda *_: None, first_scene=index, shards=1)
    assert sorted(p.name for p in parts.glob("shard-*.npz")) == sorted(p.name for p in whole.glob("shard-*.npz"))
    for path in whole.glob("shard-*.npz"):
        with np.load(path) as a, np.load(parts / path.name) as b:
            assert all(np.array_equal(a[k], b[k]) for k in a.files)
    assert sorted(p.name for p in parts.glob("manifest-*.json")) == ["manifest-0000.json", "manifest-0001.json"]
