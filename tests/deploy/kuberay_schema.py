"""KubeRay v1.7.0's own CRD schemas (../shared/kuberay/*.yaml.gz) as JSON Schemas that refuse unknown fields.

The Kubernetes API server checks a custom resource against the CRD's structural OpenAPI v3 schema
(`spec.versions[name=v1].schema.openAPIV3Schema`) and, with `kubectl apply`'s default strict field
validation, rejects fields the schema does not declare. `jsonschema` does not know the `x-kubernetes-*`
extensions, so they are translated: `x-kubernetes-int-or-string` → integer or string,
`x-kubernetes-preserve-unknown-fields` → anything goes there, `nullable` → null allowed, and every
object that lists `properties` (and has neither `additionalProperties` nor preserve-unknown-fields)
refuses other fields — that is what makes a misspelled or misplaced field fail. `metadata` at the top
(ObjectMeta, `type: object` in the CRD) gets the usual ObjectMeta fields.
"""

from __future__ import annotations

import gzip
import os
from functools import cache
from pathlib import Path

import yaml

SHARED = Path(os.environ.get("EGOMONO4D_SHARED", Path(__file__).resolve().parents[3] / "shared"))
CRD_FILES = {"RayCluster": "ray.io_rayclusters.yaml.gz", "RayJob": "ray.io_rayjobs.yaml.gz"}
_STRING_MAP = {"type": "object", "additionalProperties": {"type": "string"}}
OBJECT_META = {
    "type": "object",
    "additionalProperties": False,
    "properties": {
        "name": {"type": "string"}, "generateName": {"type": "string"}, "namespace": {"type": "string"},
        "labels": _STRING_MAP, "annotations": _STRING_MAP, "finalizers": {"type": "array", "items": {"type": "string"}},
        "ownerReferences": {"type": "array"},
    },
}  # fmt: skip


def crd_path(kind: str) -> Path:
    return SHARED / "kuberay" / CRD_FILES[kind]


def _convert(node):
    if isinstance(node, list):
        return [_convert(n) for n in node]
    if not isinstance(node, dict):
        return node
    out = {}
    for key, value in node.items():
        if key.startswith("x-kubernetes-") or key in ("nullable", "default"):
            continue
        if key == "properties":
            out[key] = {name: _convert(sub) for name, sub in value.items()}
        elif key in ("items", "additionalProperties", "anyOf", "allOf", "oneOf", "not"):
            out[key] = _convert(value)
        else:
            out[key] = value
    if node.get("x-kubernetes-int-or-string"):
        out.pop("type", None)
        out.pop("anyOf", None)
        out["type"] = ["integer", "string"]
    if node.get("nullable") and isinstance(out.get("type"), str):
        out["type"] = [out["type"], "null"]
    if "properties" in node and "additionalProperties" not in node and not node.get(
        "x-kubernetes-preserve-unknown-fields"
    ):
        out["additionalProperties"] = False
    return out


@cache
def crd_json_schema(kind: str) -> dict:
    """The JSON Schema of KubeRay v1.7.0's `kind` (`RayCluster` | `RayJob`), `ray.io/v1`."""
    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml: the CRDs are large
    crd = yaml.load(gzip.open(crd_path(kind)).read(), Loader=loader)
    assert crd["spec"]["names"]["kind"] == kind
    (version,) = [v for v in crd["spec"]["versions"] if v["name"] == "v1"]
    schema = _convert(version["schema"]["openAPIV3Schema"])
    schema["properties"]["metadata"] = OBJECT_META
    schema["properties"]["apiVersion"] = {"const": "ray.io/v1"}
    schema["properties"]["kind"] = {"const": kind}
    schema["required"] = sorted({*schema.get("required", []), "apiVersion", "kind", "metadata", "spec"})
    return schema


@cache
def _validator(kind: str):
    import jsonschema

    return jsonschema.Draft202012Validator(crd_json_schema(kind))


def schema_errors(manifest: dict) -> list[str]:
    """`"<path>: <message>"` for every place `manifest` breaks its kind's CRD schema (empty: valid)."""
    kind = manifest.get("kind")
    if kind not in CRD_FILES:
        return [f"kind: {kind!r} is not one of {sorted(CRD_FILES)}"]
    validator = _validator(kind)
    errors = sorted(validator.iter_errors(manifest), key=lambda e: list(map(str, e.absolute_path)))
    return [f"{'.'.join(map(str, e.absolute_path)) or '<root>'}: {e.message}" for e in errors]
