#!/usr/bin/env python3
"""Offline validation of deploy/k8s (run by deploy/k8s/validate.sh, which installs the deps).

1. Renders the kustomization: with `kubectl kustomize` (or `kustomize build`) when installed,
   and always with the small renderer below (namespace, labels, images, resources: the only
   kustomize features the manifests use); when both ran, their outputs must agree.
2. Validates every rendered object against the Kubernetes OpenAPI schemas bundled in the
   PyPI package kubernetes-validate, strictly (unknown fields are errors), for Kubernetes 1.27
   (the first with gRPC probes) and the newest version the package bundles.
3. Checks what schemas cannot: Services select pod templates and name existing container
   ports; probes use declared ports; the sim Service is headless and governs the StatefulSet;
   GYRO_SIMS lists exactly the StatefulSet's pod names; every ConfigMap, key and PVC referenced
   is rendered (the Secret gyro-token is created by hand: see deploy/README.md); pods run as
   the images' user (uid 10001); everything lands in one namespace.
4. Makes sure the validator is not vacuous: a copy with an unknown field must fail.

Exit status 0 when all pass; prints what was checked.
"""

import copy
import os
import shutil
import subprocess
import sys

import kubernetes_validate
import yaml

HERE = os.path.dirname(os.path.abspath(__file__))
EXTERNAL_SECRETS = {"gyro-token"}
IMAGE_UID = 10001
errors = []


def error(msg):
    errors.append(msg)
    print(f"  ERROR: {msg}")


def own_render(directory):
    """Renders a kustomization with the features these manifests use, as kustomize would."""
    with open(os.path.join(directory, "kustomization.yaml")) as f:
        k = yaml.safe_load(f)
    known = {"apiVersion", "kind", "namespace", "labels", "resources", "images"}
    unknown = set(k) - known
    if unknown:
        raise SystemExit(f"validate.py renders only {sorted(known)}; the kustomization has {sorted(unknown)}")
    objs = []
    for res in k.get("resources", []):
        with open(os.path.join(directory, res)) as f:
            objs.extend(d for d in yaml.safe_load_all(f) if d)
    ns = k.get("namespace")
    images = {i["name"]: i for i in k.get("images", [])}
    for o in objs:
        md = o.setdefault("metadata", {})
        if ns and o["kind"] != "Namespace":
            md["namespace"] = ns
        for entry in k.get("labels", []):
            md.setdefault("labels", {}).update(entry["pairs"])
            if entry.get("includeTemplates") or entry.get("includeSelectors"):
                raise SystemExit("validate.py does not render includeTemplates/includeSelectors")
        for c in containers(o):
            name, _, tag = c["image"].partition(":")
            if name in images:
                i = images[name]
                c["image"] = i.get("newName", name) + ":" + i.get("newTag", tag or "latest")
    return objs


def tool_render(directory):
    for cmd in (["kubectl", "kustomize", directory], ["kustomize", "build", directory]):
        if shutil.which(cmd[0]):
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            return " ".join(cmd[:2]), [d for d in yaml.safe_load_all(out) if d]
    return None, None


def key(o):
    return (o["kind"], o["metadata"].get("namespace", ""), o["metadata"]["name"])


def pod_spec(o):
    if o["kind"] in ("Deployment", "StatefulSet", "DaemonSet", "Job"):
        return o["spec"]["template"]["spec"]
    return None


def containers(o):
    spec = pod_spec(o)
    return spec.get("containers", []) + spec.get("initContainers", []) if spec else []


def check_semantics(objs):
    by_kind = {}
    for o in objs:
        by_kind.setdefault(o["kind"], {})[o["metadata"]["name"]] = o
    workloads = [o for o in objs if pod_spec(o) is not None]
    namespaces = {o["metadata"].get("namespace") for o in objs if o["kind"] != "Namespace"}
    if len(namespaces) != 1 or None in namespaces:
        error(f"objects are not all in one namespace: {namespaces}")
    ns = next(iter(namespaces))
    if ns not in by_kind.get("Namespace", {}):
        error(f"namespace {ns} is not rendered")

    for w in workloads:
        name = f"{w['kind']}/{w['metadata']['name']}"
        tmpl_labels = w["spec"]["template"]["metadata"].get("labels", {})
        sel = w["spec"]["selector"]["matchLabels"]
        if any(tmpl_labels.get(k) != v for k, v in sel.items()):
            error(f"{name}: selector {sel} does not match its template labels")
        spec = pod_spec(w)
        sc = spec.get("securityContext", {})
        if sc.get("runAsUser") != IMAGE_UID or not sc.get("runAsNonRoot"):
            error(f"{name}: pods must run as non-root uid {IMAGE_UID} (the images' user)")
        volumes = {v["name"]: v for v in spec.get("volumes", [])}
        for v in volumes.values():
            claim = v.get("persistentVolumeClaim", {}).get("claimName")
            if claim and claim not in by_kind.get("PersistentVolumeClaim", {}):
                error(f"{name}: PVC {claim} is not rendered")
        for c in containers(w):
            ports = {p.get("name"): p["containerPort"] for p in c.get("ports", [])}
            numbers = set(ports.values())
            for m in c.get("volumeMounts", []):
                if m["name"] not in volumes:
                    error(f"{name}: mount of unknown volume {m['name']}")
            if "resources" not in c or "requests" not in c["resources"]:
                error(f"{name}/{c['name']}: no resource requests")
            for probe_name in ("startupProbe", "readinessProbe", "livenessProbe"):
                p = c.get(probe_name)
                if p is None:
                    if probe_name != "startupProbe":
                        error(f"{name}/{c['name']}: no {probe_name}")
                    continue
                for kind in ("grpc", "httpGet", "tcpSocket"):
                    if kind in p:
                        port = p[kind]["port"]
                        ok = port in ports if isinstance(port, str) else port in numbers
                        if not ok:
                            error(f"{name}/{c['name']}: {probe_name} uses undeclared port {port}")
            env = {e["name"]: e for e in c.get("env", [])}
            for e in env.values():
                ref = e.get("valueFrom", {})
                if "configMapKeyRef" in ref:
                    r = ref["configMapKeyRef"]
                    cm = by_kind.get("ConfigMap", {}).get(r["name"])
                    if cm is None or r["key"] not in cm.get("data", {}):
                        error(f"{name}: env {e['name']} refers to missing ConfigMap key {r['name']}/{r['key']}")
                if "secretKeyRef" in ref:
                    r = ref["secretKeyRef"]
                    if r["name"] not in by_kind.get("Secret", {}) and r["name"] not in EXTERNAL_SECRETS:
                        error(f"{name}: env {e['name']} refers to unknown Secret {r['name']}")
            for ef in c.get("envFrom", []):
                r = ef.get("configMapRef")
                if r and r["name"] not in by_kind.get("ConfigMap", {}):
                    error(f"{name}: envFrom refers to missing ConfigMap {r['name']}")

    for svc in by_kind.get("Service", {}).values():
        name = f"Service/{svc['metadata']['name']}"
        sel = svc["spec"].get("selector", {})
        targets = [w for w in workloads
                   if all(w["spec"]["template"]["metadata"].get("labels", {}).get(k) == v for k, v in sel.items())]
        if not targets:
            error(f"{name}: selector {sel} matches no pod template")
        for p in svc["spec"]["ports"]:
            tp = p.get("targetPort", p["port"])
            for w in targets:
                cports = [cp for c in containers(w) for cp in c.get("ports", [])]
                if not any(cp.get("name") == tp or cp["containerPort"] == tp for cp in cports):
                    error(f"{name}: targetPort {tp} is not a port of {w['kind']}/{w['metadata']['name']}")

    # The sims: a StatefulSet governed by a headless Service; GYRO_SIMS names its pods.
    sts = by_kind.get("StatefulSet", {}).get("sim")
    if sts is None:
        error("no StatefulSet sim")
        return
    svc = by_kind.get("Service", {}).get(sts["spec"]["serviceName"])
    if svc is None or svc["spec"].get("clusterIP") != "None":
        error("the sim StatefulSet's serviceName is not a headless Service")
    port = svc["spec"]["ports"][0]["port"] if svc else 50051
    want = [f"http://sim-{i}.{sts['spec']['serviceName']}:{port}" for i in range(sts["spec"]["replicas"])]
    sims = by_kind["ConfigMap"]["gyro-config"]["data"]["GYRO_SIMS"].split(",")
    if sims != want:
        error(f"GYRO_SIMS is {sims}, the StatefulSet's pods are {want}")
    learner = by_kind.get("Deployment", {}).get("learner")
    if learner is None or learner["spec"].get("strategy", {}).get("type") != "Recreate":
        error("the learner Deployment must use the Recreate strategy (one writer on a RWO volume)")


def main():
    sys.stdout.reconfigure(line_buffering=True)
    objs = own_render(HERE)
    print(f"rendered {len(objs)} objects with validate.py's renderer: "
          + ", ".join(f"{k}/{n}" for k, _, n in map(key, objs)))
    tool, tool_objs = tool_render(HERE)
    if tool:
        a = {key(o): o for o in objs}
        b = {key(o): o for o in tool_objs}
        if a != b:
            for k in sorted(set(a) | set(b)):
                if a.get(k) != b.get(k):
                    error(f"{tool} and validate.py render {k} differently")
        else:
            print(f"{tool} renders the same {len(b)} objects")
    else:
        print("no kubectl or kustomize binary: validated validate.py's rendering only")

    versions = ["1.27.0", kubernetes_validate.utils.latest_version()]
    for v in versions:
        for o in objs:
            try:
                kubernetes_validate.validate(o, v, strict=True)
            except kubernetes_validate.ValidationError as e:
                error(f"{key(o)} fails the Kubernetes {v} schema: {e.message} at {list(e.path)}")
            except kubernetes_validate.SchemaNotFoundError as e:
                error(f"{key(o)}: no schema for Kubernetes {v}: {e}")
        print(f"schema (strict, Kubernetes {v}): {len(objs)} objects checked")

    check_semantics(objs)
    print("references, ports, probes, selectors, GYRO_SIMS vs the StatefulSet: checked")

    # The validator must reject a broken manifest.
    broken = copy.deepcopy(next(o for o in objs if o["kind"] == "StatefulSet"))
    broken["spec"]["template"]["spec"]["containers"][0]["readinessProbe"]["grpcc"] = {"port": 1}
    try:
        kubernetes_validate.validate(broken, versions[0], strict=True)
        error("strict validation accepted an unknown field (readinessProbe.grpcc)")
    except kubernetes_validate.ValidationError:
        print("self-test: an unknown field is rejected")

    if errors:
        print(f"deploy/k8s: {len(errors)} problem(s)")
        return 1
    print("deploy/k8s: valid")
    return 0


if __name__ == "__main__":
    sys.exit(main())
