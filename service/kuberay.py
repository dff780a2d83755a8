"""The Ray cluster a KubeRay manifest offers (`RayCluster` or `RayJob`), as `service.runtime.plan` resources.

`cluster_of_manifest(path_or_dict)` → `{node name: {"CPU": n, "GPU": g, "memory": bytes, ...}}` with the
head node and every worker group at its largest size (`maxReplicas` × `numOfHosts` pods), so
`service.runtime.plan.check_feasibility(spec, cluster)` can tell before anything is deployed whether a job
spec's replicas and stage tasks fit the manifests. Per pod, like KubeRay: `rayStartParams`
`num-cpus` / `num-gpus` / `memory` / `resources` win, else the Ray container's resource limits
(then requests): `cpu`, `nvidia.com/gpu`, `memory`.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

_SUFFIX = {"": 1, "m": 1e-3, "k": 1e3, "M": 1e6, "G": 1e9, "T": 1e12, "P": 1e15,
           "Ki": 2**10, "Mi": 2**20, "Gi": 2**30, "Ti": 2**40, "Pi": 2**50}  # fmt: skip
_QUANTITY = re.compile(r"^([0-9.]+(?:[eE][-+]?[0-9]+)?)(m|k|M|G|T|P|Ki|Mi|Gi|Ti|Pi)?$")


def quantity(value: str | int | float) -> float:
    """A Kubernetes quantity (`"4"`, `"500m"`, `"16Gi"`) as a number (cores, bytes, devices)."""
    match = _QUANTITY.match(str(value).strip())
    if not match:
        raise ValueError(f"not a Kubernetes quantity: {value!r}")
    return float(match.group(1)) * _SUFFIX[match.group(2) or ""]


def _pod_resources(group: dict) -> dict[str, float]:
    params = group.get("rayStartParams") or {}
    container = group["template"]["spec"]["containers"][0]  # KubeRay: the Ray container is the first
    limits = {**(container.get("resources", {}).get("requests") or {}),
              **(container.get("resources", {}).get("limits") or {})}  # fmt: skip
    out: dict[str, float] = {}
    if "num-cpus" in params:
        out["CPU"] = float(params["num-cpus"])
    elif "cpu" in limits:
        out["CPU"] = float(int(quantity(limits["cpu"])))  # Ray rounds a fractional CPU limit down
    if "num-gpus" in params:
        out["GPU"] = float(params["num-gpus"])
    elif "nvidia.com/gpu" in limits:
        out["GPU"] = quantity(limits["nvidia.com/gpu"])
    if "memory" in params:
        out["memory"] = float(params["memory"])
    elif "memory" in limits:
        out["memory"] = quantity(limits["memory"])
    if "resources" in params:  # a JSON object string, e.g. '"{\"accel\": 1}"'
        out.update({k: float(v) for k, v in json.loads(str(params["resources"]).strip("'\"")).items()})
    return {k: v for k, v in out.items() if v}


def cluster_of_manifest(source: str | Path | dict[str, Any]) -> dict[str, dict[str, float]]:
    """Head + every worker group at `maxReplicas` of a RayCluster / RayJob manifest (file or dict)."""
    import yaml

    manifest = source if isinstance(source, dict) else yaml.safe_load(Path(source).read_text())
    kind = manifest.get("kind")
    if kind == "RayCluster":
        spec = manifest["spec"]
    elif kind == "RayJob":
        spec = manifest["spec"]["rayClusterSpec"]
    else:
        raise ValueError(f"KubeRay manifest: kind must be RayCluster or RayJob, got {kind!r}")
    cluster = {"head": _pod_resources(spec["headGroupSpec"])}
    for group in spec.get("workerGroupSpecs") or []:
        pods = int(group.get("maxReplicas", group.get("replicas", 0))) * int(group.get("numOfHosts", 1))
        for index in range(pods):
            cluster[f"{group['groupName']}-{index}"] = _pod_resources(group)
    return cluster
