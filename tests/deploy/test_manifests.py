"""deploy/: the manifests parse and point at the real entrypoint and job specs."""

from __future__ import annotations

import shlex
import tomllib
from pathlib import Path

import yaml

from jobs.spec import load_spec
from service.cli.main import COMMANDS, build_parser

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"


def _load(name: str) -> dict:
    return yaml.safe_load((DEPLOY / name).read_text())


def _console_script() -> str:
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["egomono4d"] == "service.cli.main:main"
    return "egomono4d"


def _containers(pod_template: dict) -> list[dict]:
    return pod_template["spec"]["containers"]


def test_raycluster_has_head_and_autoscaling_gpu_group():
    rc = _load("kuberay/raycluster.yaml")
    assert rc["apiVersion"] == "ray.io/v1" and rc["kind"] == "RayCluster"
    assert rc["spec"]["rayVersion"] == "2.60.1" and rc["spec"]["enableInTreeAutoscaling"] is True
    (gpu,) = rc["spec"]["workerGroupSpecs"]
    assert gpu["minReplicas"] < gpu["maxReplicas"]
    limits = _containers(gpu["template"])[0]["resources"]["limits"]
    assert limits["nvidia.com/gpu"] == "1"
    head_ports = {p["name"]: p["containerPort"] for p in _containers(rc["spec"]["headGroupSpec"]["template"])[0]["ports"]}
    assert head_ports["dashboard"] == 8265 and head_ports["metrics"] == 8080


def test_rayjob_entrypoint_is_the_cli_run_command():
    job = _load("kuberay/rayjob.yaml")
    assert job["kind"] == "RayJob"
    argv = shlex.split(job["spec"]["entrypoint"])
    assert argv[0] == _console_script()
    assert tuple(argv[1:2]) in COMMANDS and COMMANDS[("run",)][0] == "service.cli.cmd_run"
    args = build_parser(("run",)).parse_args(argv[1:])
    assert args.address == "auto"
    spec = load_spec(REPO / args.spec)  # the spec it names exists and validates
    assert spec.resources.gpus_per_replica == 1
    gpu = job["spec"]["rayClusterSpec"]["workerGroupSpecs"][0]
    assert gpu["maxReplicas"] >= spec.resources.model_replicas


def test_dockerfile_installs_the_package_and_cli():
    text = (DEPLOY / "Dockerfile").read_text()
    assert "rayproject/ray:2.60.1" in text
    for path in ("egomono4d", "service", "jobs"):
        assert f"COPY {path} ./{path}" in text
    assert "pip install" in text and "egomono4d --help" in text
    images = {_containers(_load("kuberay/raycluster.yaml")["spec"]["headGroupSpec"]["template"])[0]["image"]}
    assert images == {"egomono4d:0.1.0"} and "egomono4d:0.1.0" in text


def test_prometheus_scrapes_ray_metrics():
    prom = _load("prometheus/prometheus.yml")
    jobs = {j["job_name"]: j for j in prom["scrape_configs"]}
    assert jobs["ray"]["file_sd_configs"][0]["files"] == ["/tmp/ray/prom_metrics_service_discovery.json"]
    assert "kubernetes_sd_configs" in jobs["ray-kubernetes"]
