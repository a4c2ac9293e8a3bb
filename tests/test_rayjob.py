"""deploy/rayjob.yaml passes KubeRay's RayJob CRD schema, and runs a job our config accepts.

The schema is the CRD's `openAPIV3Schema` (../shared/kuberay, see its SOURCES.md), with unknown
fields refused as `kubectl apply` refuses them (strict field validation); the CEL rules
(`x-kubernetes-validations`) are the API server's and are not checked here.
"""

import copy
import re
import shlex
from pathlib import Path

import jsonschema
import pytest
import yaml

from orchestration.config import load

REPO = Path(__file__).resolve().parents[1]
MANIFEST = REPO / "deploy" / "rayjob.yaml"


def strict(schema: dict) -> dict:
    """The schema with every object that lists its properties closed to others."""
    if isinstance(schema, dict):
        schema = {k: strict(v) for k, v in schema.items()}
        if "properties" in schema and "additionalProperties" not in schema:
            schema["additionalProperties"] = False
    elif isinstance(schema, list):
        schema = [strict(v) for v in schema]
    return schema


@pytest.fixture(scope="module")
def validator(kuberay_crd: Path) -> jsonschema.Draft7Validator:
    crd = yaml.safe_load(kuberay_crd.read_text())
    (version,) = [v for v in crd["spec"]["versions"] if v["storage"]]
    assert version["name"] == "v1"
    return jsonschema.Draft7Validator(strict(version["schema"]["openAPIV3Schema"]))


def load_manifest() -> dict:
    return yaml.safe_load(MANIFEST.read_text())


def test_rayjob_is_valid_and_runs_the_main_job(validator):
    job = load_manifest()
    validator.validate(job)
    assert (job["apiVersion"], job["kind"]) == ("ray.io/v1", "RayJob")
    spec = job["spec"]
    # The main job, with the overrides of the README's cluster.yaml section, accepted by our
    # config as they stand (the DAG starts nothing before this check).
    args = shlex.split(spec["entrypoint"])
    assert args[:4] == ["python", "-m", "orchestration.run", "K=20"]
    cfg = load(args[3:])
    assert cfg.K == 20 and cfg.train.use_gpu
    assert cfg.output.startswith("s3://") and cfg.mlflow.tracking_uri.startswith("http")
    cluster = spec["rayClusterSpec"]
    head = cluster["headGroupSpec"]["template"]["spec"]["containers"][0]
    assert "nvidia.com/gpu" not in head["resources"]["limits"]
    (workers,) = cluster["workerGroupSpecs"]
    assert workers["minReplicas"] == 0 and workers["maxReplicas"] >= 20  # autoscales to K=20
    assert cluster["enableInTreeAutoscaling"] is True
    worker = workers["template"]["spec"]["containers"][0]
    assert worker["resources"]["limits"]["nvidia.com/gpu"] == "1"
    # One image everywhere, built by deploy/Dockerfile from the pyproject, on the same Ray.
    assert head["image"] == worker["image"]
    dockerfile = (REPO / "deploy" / "Dockerfile").read_text()
    (base,) = re.findall(r"^FROM rayproject/ray:(\S+)-py\d+-gpu$", dockerfile, re.MULTILINE)
    assert base == cluster["rayVersion"]
    assert "pip install --no-cache-dir . " in dockerfile
    assert "COPY --chown=ray:users pyproject.toml" in dockerfile


@pytest.mark.parametrize(
    "path, value, message",
    [
        (("spec", "rayClusterSpec", "workerGroupSpecs", 0, "maxReplicas"), "twenty", "integer"),
        (("spec", "rayClusterSpec", "headGroupSpec", "rayStartParams", "num-gpus"), 0, "string"),
        (("spec", "shutdownAfterJobFinish"), True, "shutdownAfterJobFinish"),  # a typo
    ],
)
def test_a_broken_field_fails_validation(validator, path, value, message):
    broken = copy.deepcopy(load_manifest())
    node = broken
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    with pytest.raises(jsonschema.ValidationError, match=message):
        validator.validate(broken)


def test_a_missing_required_field_fails_validation(validator):
    broken = copy.deepcopy(load_manifest())
    del broken["spec"]["rayClusterSpec"]["workerGroupSpecs"][0]["groupName"]
    with pytest.raises(jsonschema.ValidationError, match="groupName"):
        validator.validate(broken)
