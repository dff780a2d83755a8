"""deploy/: the KubeRay manifests against KubeRay v1.7.0's own CRD schemas, token auth wired from a Secret,
no client port, the dashboard only through the head Service, every ready job spec fits the manifests'
cluster (service.runtime.plan.check_feasibility), and the image/entrypoint/scrape config point at the real things."""

from __future__ import annotations

import copy
import shlex
import tomllib
from pathlib import Path

import pytest
import yaml

from jobs.spec import load_spec
from service.cli.main import COMMANDS, build_parser
from service.kuberay import cluster_of_manifest, quantity
from tests.deploy.kuberay_schema import crd_path, schema_errors

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
MANIFESTS = ("kuberay/raycluster.yaml", "kuberay/rayjob.yaml")
SECRET, SECRET_KEY = "egomono4d-ray-token", "auth_token"  # KubeRay's authOptions.secretName needs key auth_token
IMAGE_ROOT = "/opt/egomono4d"  # the Dockerfile's WORKDIR


def _load(name: str) -> dict:
    return yaml.safe_load((DEPLOY / name).read_text())


def _cluster_spec(manifest: dict) -> dict:
    return manifest["spec"]["rayClusterSpec"] if manifest["kind"] == "RayJob" else manifest["spec"]


def _groups(manifest: dict) -> list[dict]:
    spec = _cluster_spec(manifest)
    return [spec["headGroupSpec"], *spec["workerGroupSpecs"]]


@pytest.fixture(scope="module", autouse=True)
def _crds():
    for kind in ("RayCluster", "RayJob"):
        if not crd_path(kind).exists():
            pytest.skip(f"KubeRay CRDs not found at {crd_path(kind)} (set EGOMONO4D_SHARED)")


@pytest.mark.parametrize("name", MANIFESTS)
def test_manifest_matches_kuberay_v170_crd_schema(name):
    assert schema_errors(_load(name)) == []


def test_misplaced_misspelled_or_mistyped_fields_fail_the_schema():
    rc = _load("kuberay/raycluster.yaml")
    bad = copy.deepcopy(rc)
    worker = bad["spec"]["workerGroupSpecs"][0]
    worker["template"]["spec"]["env"] = worker["template"]["spec"]["containers"][0].pop("env")  # pod, not container
    assert schema_errors(bad) == [
        "spec.workerGroupSpecs.0.template.spec: Additional properties are not allowed ('env' was unexpected)"
    ]
    bad = copy.deepcopy(rc)
    bad["spec"]["headGroupSpec"]["autoscalerOptions"] = bad["spec"].pop("autoscalerOptions")  # wrong level
    bad["spec"]["workerGroupSpecs"][0]["maxReplica"] = 4  # misspelled
    bad["spec"]["headGroupSpec"]["rayStartParams"]["num-cpus"] = 4  # must be a string
    bad["spec"]["authOptions"]["mode"] = "tokens"  # not an enum value
    errors = "\n".join(schema_errors(bad))
    assert "spec.headGroupSpec: Additional properties are not allowed ('autoscalerOptions'" in errors
    assert "spec.workerGroupSpecs.0: Additional properties are not allowed ('maxReplica'" in errors
    assert "spec.headGroupSpec.rayStartParams.num-cpus: 4 is not of type 'string'" in errors
    assert "spec.authOptions.mode: 'tokens' is not one of ['disabled', 'token']" in errors
    job = _load("kuberay/rayjob.yaml")
    job["spec"]["rayClusterSpec"]["entrypoint"] = job["spec"].pop("entrypoint")  # belongs to the RayJob spec
    assert any("rayClusterSpec: Additional properties are not allowed ('entrypoint'" in e for e in schema_errors(job))


@pytest.mark.parametrize("name", MANIFESTS)
def test_token_auth_from_the_secret_on_head_and_workers(name):
    manifest = _load(name)
    assert _cluster_spec(manifest)["authOptions"] == {"mode": "token", "secretName": SECRET}
    for group in _groups(manifest):
        for container in group["template"]["spec"]["containers"]:
            env = {e["name"]: e for e in container.get("env", [])}
            assert env["RAY_AUTH_MODE"] == {"name": "RAY_AUTH_MODE", "value": "token"}, container["name"]
            assert "value" not in env["RAY_AUTH_TOKEN"]  # never a literal token in a manifest
            assert env["RAY_AUTH_TOKEN"]["valueFrom"] == {"secretKeyRef": {"name": SECRET, "key": SECRET_KEY}}
    readme = (DEPLOY / "README.md").read_text()
    assert f"kubectl create secret generic {SECRET} --from-literal={SECRET_KEY}=" in readme


@pytest.mark.parametrize("name", MANIFESTS)
def test_no_client_port_and_dashboard_only_through_the_service(name):
    manifest = _load(name)
    head = _cluster_spec(manifest)["headGroupSpec"]
    assert head["serviceType"] == "ClusterIP" and not head.get("enableIngress", False)
    assert "ray-client-server-port" not in head["rayStartParams"]
    for group in _groups(manifest):
        for container in group["template"]["spec"]["containers"]:
            for port in container.get("ports", []):
                assert port["containerPort"] != 10001 and port.get("name") != "client", (name, port)
                assert "hostPort" not in port  # nothing bound on the node's address
        assert not group["template"]["spec"].get("hostNetwork", False)
    # KubeRay builds the head Service from the head container's ports: exactly these
    ports = {p["name"]: p["containerPort"] for p in head["template"]["spec"]["containers"][0]["ports"]}
    assert ports == {"gcs": 6379, "dashboard": 8265, "metrics": 8080}
    readme = (DEPLOY / "README.md").read_text()
    assert "kubectl port-forward svc/egomono4d-head-svc 8265:8265" in readme


def test_quantities_and_manifest_cluster():
    assert quantity("500m") == 0.5 and quantity("16Gi") == 16 * 2**30 and quantity(2) == 2.0
    with pytest.raises(ValueError, match="not a Kubernetes quantity"):
        quantity("16 GB")
    cluster = cluster_of_manifest(DEPLOY / "kuberay/raycluster.yaml")
    assert cluster["head"] == {"CPU": 4.0, "memory": 16 * 2**30}  # num-cpus param; no GPU on the head
    workers = [n for n in cluster if n.startswith("gpu-workers-")]
    assert len(workers) == 16 and cluster["gpu-workers-0"] == {"CPU": 8.0, "GPU": 1.0, "memory": 64 * 2**30}


def _ready_reconstruct_specs() -> list[Path]:
    paths = [p for p in sorted((REPO / "jobs").glob("*.yaml")) if yaml.safe_load(p.read_text()).get("kind",
             "reconstruct") == "reconstruct"]  # fmt: skip
    assert len(paths) >= 4
    return paths


@pytest.mark.parametrize("path", _ready_reconstruct_specs(), ids=lambda p: p.name)
def test_every_ready_job_spec_fits_the_raycluster(path):
    from service.runtime.plan import check_feasibility

    raw = yaml.safe_load(path.read_text())
    model = raw.get("model") or {}
    # jobs/demo-real.yaml gets its checkpoint from the demo; resources do not depend on it
    fill = model.get("name", "egomono4d") == "egomono4d" and not model.get("checkpoint")
    spec = load_spec(path, {"model.checkpoint": "/models/egomono4d/egomono4d.ckpt"} if fill else None)
    cluster = cluster_of_manifest(DEPLOY / "kuberay/raycluster.yaml")
    assert check_feasibility(spec, cluster) == []
    # the arithmetic, independently: enough GPUs for the replicas, and a node with the CPUs of each stage
    r = spec.resources
    replicas = r.model_replicas if isinstance(r.model_replicas, int) else 1
    assert sum(n.get("GPU", 0) for n in cluster.values()) >= replicas * r.gpus_per_replica
    largest_cpu = max(n.get("CPU", 0) for n in cluster.values())
    assert largest_cpu >= max(r.cpus_per_replica, r.cpus_per_decode, r.cpus_per_correspond, r.cpus_per_finish)


def test_rayjob_spec_fits_its_own_cluster_and_a_smaller_one_is_refused():
    from service.runtime.plan import check_feasibility

    job = _load("kuberay/rayjob.yaml")
    spec = load_spec(_rayjob_spec_path(job))
    assert check_feasibility(spec, cluster_of_manifest(job)) == []
    small = copy.deepcopy(job)
    small["spec"]["rayClusterSpec"]["workerGroupSpecs"][0]["maxReplicas"] = spec.resources.model_replicas // 2
    problems = check_feasibility(spec, cluster_of_manifest(small))
    assert problems and f"model_replicas={spec.resources.model_replicas}" in problems[0]


def _rayjob_spec_path(job: dict) -> Path:
    argv = shlex.split(job["spec"]["entrypoint"])
    args = build_parser(("run",)).parse_args(argv[1:])
    assert args.spec.startswith(IMAGE_ROOT + "/")  # absolute in the image: independent of the job's cwd
    return REPO / args.spec[len(IMAGE_ROOT) + 1 :]


def test_rayjob_entrypoint_is_the_cli_run_command():
    job = _load("kuberay/rayjob.yaml")
    argv = shlex.split(job["spec"]["entrypoint"])
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert argv[0] == "egomono4d" and scripts["egomono4d"] == "service.cli.main:main"
    assert tuple(argv[1:2]) in COMMANDS and COMMANDS[("run",)][0] == "service.cli.cmd_run"
    assert build_parser(("run",)).parse_args(argv[1:]).address == "auto"
    assert _rayjob_spec_path(job).is_file()


def test_dockerfile_installs_the_package_extras_and_cli():
    text = (DEPLOY / "Dockerfile").read_text()
    assert "rayproject/ray:2.60.1" in text and f"WORKDIR {IMAGE_ROOT}" in text
    for path in ("egomono4d", "service", "jobs"):
        assert f"COPY {path} ./{path}" in text
    install = next(line for line in text.splitlines() if 'pip install --no-cache-dir ".[' in line)
    extras = set(install.split('".[')[1].split(']"')[0].split(","))
    declared = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert {"s3", "gcs", "train"} <= extras <= set(declared)
    assert "egomono4d --help" in text and "RAY_AUTH_MODE=token" in text
    images = {c["image"] for name in MANIFESTS for g in _groups(_load(name)) for c in g["template"]["spec"]["containers"]}
    assert images == {"egomono4d:0.1.0"} and "egomono4d:0.1.0" in text


def test_prometheus_scrapes_ray_metrics():
    prom = _load("prometheus/prometheus.yml")
    jobs = {j["job_name"]: j for j in prom["scrape_configs"]}
    assert jobs["ray"]["file_sd_configs"][0]["files"] == ["/tmp/ray/prom_metrics_service_discovery.json"]
    assert "kubernetes_sd_configs" in jobs["ray-kubernetes"]
    for name in MANIFESTS:  # the pods it keeps: app=egomono4d, annotated with the metrics port
        for group in _groups(_load(name)):
            meta = group["template"]["metadata"]
            assert meta["labels"]["app"] == "egomono4d" and meta["annotations"]["prometheus.io/scrape"] == "true"
            assert meta["annotations"]["prometheus.io/port"] == group["rayStartParams"]["metrics-export-port"]
