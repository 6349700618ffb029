#!/usr/bin/env python3
"""A tiny, strict kustomize renderer for the subset deploy/k8s uses, so that the overlays can be
validated where neither `kubectl kustomize` nor `kustomize` exists.

Supported kustomization fields (anything else is an error, so the renderer never silently
renders something different from kustomize): resources (files or kustomization directories),
components, namespace, images (name, newName, newTag, digest), patches (path to a
strategic-merge patch, optional target {kind, name}). Strategic merge follows Kubernetes'
patch merge keys for the lists these manifests touch (containers, env, ports, volumes,
volumeMounts, ...); every other list is replaced, as for atomic lists such as an HPA's metrics.

    python3 deploy/tools/render.py deploy/k8s/overlays/example > rendered.yaml
"""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import yaml

KUSTOMIZATION_FILES = ("kustomization.yaml", "kustomization.yml", "Kustomization")
SUPPORTED = {
    "Kustomization": {"apiVersion", "kind", "resources", "components", "namespace", "images", "patches"},
    "Component": {"apiVersion", "kind", "resources", "patches", "images"},
}
CLUSTER_SCOPED = {
    "Namespace",
    "ClusterRole",
    "ClusterRoleBinding",
    "CustomResourceDefinition",
    "PriorityClass",
    "StorageClass",
    "PersistentVolume",
    "APIService",
}
# Patch merge keys of the lists that appear in these manifests (Kubernetes' patchMergeKey).
MERGE_KEYS = {
    "containers": "name",
    "initContainers": "name",
    "ephemeralContainers": "name",
    "env": "name",
    "volumes": "name",
    "volumeMounts": "mountPath",
    "imagePullSecrets": "name",
    "topologySpreadConstraints": "topologyKey",
}


class RenderError(Exception):
    pass


def _kustomization_file(d: Path) -> Path:
    for name in KUSTOMIZATION_FILES:
        if (d / name).is_file():
            return d / name
    raise RenderError(f"{d}: no kustomization.yaml")


def _load_docs(path: Path) -> list[dict]:
    with path.open() as f:
        return [d for d in yaml.safe_load_all(f) if d is not None]


def _merge_key(field: str, items: list) -> str | None:
    if field == "ports":  # container ports merge on containerPort, Service ports on port
        if all(isinstance(i, dict) and "containerPort" in i for i in items):
            return "containerPort"
        if all(isinstance(i, dict) and "port" in i for i in items):
            return "port"
        return None
    return MERGE_KEYS.get(field)


def strategic_merge(base, patch, field: str = ""):
    """Merge `patch` into `base` (both plain YAML values); returns a new value."""
    if isinstance(base, dict) and isinstance(patch, dict):
        out = copy.deepcopy(base)
        for k, v in patch.items():
            if v is None:
                out.pop(k, None)
            elif k in out:
                out[k] = strategic_merge(out[k], v, k)
            else:
                out[k] = copy.deepcopy(v)
        return out
    if isinstance(base, list) and isinstance(patch, list):
        key = _merge_key(field, base + patch)
        if key is None:
            return copy.deepcopy(patch)
        out = copy.deepcopy(base)
        for item in patch:
            for i, existing in enumerate(out):
                if existing.get(key) == item.get(key):
                    out[i] = strategic_merge(existing, item, field)
                    break
            else:
                out.append(copy.deepcopy(item))
        return out
    return copy.deepcopy(patch)


def _pod_specs(obj: dict):
    spec = obj.get("spec") or {}
    if obj.get("kind") == "Pod":
        yield spec
    tmpl = spec.get("template")
    if isinstance(tmpl, dict) and isinstance(tmpl.get("spec"), dict):
        yield tmpl["spec"]
    job = spec.get("jobTemplate", {}).get("spec", {}).get("template", {}).get("spec")
    if isinstance(job, dict):
        yield job


def _image_name(ref: str) -> str:
    if "@" in ref:
        ref = ref.split("@", 1)[0]
    last = ref.rsplit("/", 1)[-1]
    if ":" in last:
        ref = ref[: len(ref) - len(last)] + last.split(":", 1)[0]
    return ref


def _apply_images(objs: list[dict], images: list[dict]) -> None:
    for img in images:
        for obj in objs:
            for pod in _pod_specs(obj):
                for c in pod.get("initContainers", []) + pod.get("containers", []):
                    if _image_name(c.get("image", "")) != img["name"]:
                        continue
                    ref = img.get("newName", img["name"])
                    if "digest" in img:
                        ref += "@" + img["digest"]
                    elif "newTag" in img:
                        ref += ":" + str(img["newTag"])
                    elif ":" in c["image"].rsplit("/", 1)[-1]:
                        ref += ":" + c["image"].rsplit(":", 1)[1]
                    c["image"] = ref


def _apply_patches(objs: list[dict], patches: list[dict], root: Path) -> None:
    for p in patches:
        unknown = set(p) - {"path", "target"}
        if unknown or "path" not in p:
            raise RenderError(f"{root}: unsupported patch fields {sorted(unknown) or ['(no path)']}")
        docs = _load_docs(root / p["path"])
        if len(docs) != 1:
            raise RenderError(f"{root / p['path']}: expected one patch document")
        patch = docs[0]
        target = p.get("target") or {
            "kind": patch.get("kind"),
            "name": patch.get("metadata", {}).get("name"),
        }
        if set(target) - {"kind", "name"}:
            raise RenderError(f"{root}: unsupported target fields {sorted(set(target) - {'kind', 'name'})}")
        hits = [
            i
            for i, o in enumerate(objs)
            if o.get("kind") == target.get("kind") and o.get("metadata", {}).get("name") == target.get("name")
        ]
        if not hits:
            raise RenderError(f"{root / p['path']}: no {target.get('kind')}/{target.get('name')} to patch")
        body = {k: v for k, v in patch.items() if k not in ("apiVersion", "kind", "metadata")}
        meta = {k: v for k, v in (patch.get("metadata") or {}).items() if k not in ("name", "namespace")}
        for i in hits:
            merged = strategic_merge(objs[i], body)
            if meta:
                merged["metadata"] = strategic_merge(merged.get("metadata", {}), meta)
            objs[i] = merged


def render(directory: str | Path, _kind: str = "Kustomization") -> list[dict]:
    root = Path(directory)
    k = _load_docs(_kustomization_file(root))[0]
    kind = k.get("kind", "Kustomization")
    if kind != _kind:
        raise RenderError(f"{root}: expected a {_kind}, found {kind}")
    unknown = set(k) - SUPPORTED[kind]
    if unknown:
        raise RenderError(f"{root}: fields the renderer does not support: {sorted(unknown)}")
    objs: list[dict] = []
    for r in k.get("resources", []):
        p = root / r
        objs.extend(render(p) if p.is_dir() else _load_docs(p))
    for c in k.get("components", []):
        comp = root / c
        ck = _load_docs(_kustomization_file(comp))[0]
        if ck.get("kind") != "Component":
            raise RenderError(f"{comp}: not a Component")
        if set(ck) - SUPPORTED["Component"]:
            raise RenderError(f"{comp}: unsupported fields {sorted(set(ck) - SUPPORTED['Component'])}")
        for r in ck.get("resources", []):
            objs.extend(_load_docs(comp / r))
        _apply_patches(objs, ck.get("patches", []), comp)
        _apply_images(objs, ck.get("images", []))
    _apply_patches(objs, k.get("patches", []), root)
    if "namespace" in k:
        for o in objs:
            if o.get("kind") not in CLUSTER_SCOPED:
                o.setdefault("metadata", {})["namespace"] = k["namespace"]
    _apply_images(objs, k.get("images", []))
    ids = [(o.get("apiVersion"), o.get("kind"), o.get("metadata", {}).get("namespace"), o["metadata"]["name"]) for o in objs]
    dup = {i for i in ids if ids.count(i) > 1}
    if dup:
        raise RenderError(f"{root}: duplicate objects {sorted(map(str, dup))}")
    return objs


def dump(objs: list[dict]) -> str:
    return yaml.safe_dump_all(objs, sort_keys=False, default_flow_style=False)


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(f"usage: {argv[0]} KUSTOMIZATION_DIR", file=sys.stderr)
        return 2
    try:
        sys.stdout.write(dump(render(argv[1])))
    except (RenderError, OSError, yaml.YAMLError) as e:
        print(f"render: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
