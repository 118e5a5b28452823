#!/usr/bin/env python3
"""Offline validation of deploy/k8s (run by deploy/k8s/validate.sh, which installs the deps).

Two kustomizations: deploy/k8s (the learner and the sims) and deploy/k8s/sweep (the Indexed Job
of one external sweep's workers and its ReadWriteMany claim, applied on top of the first).

1. Renders each kustomization: with `kubectl kustomize` (or `kustomize build`) when installed,
   and always with the small renderer below (namespace, labels, images, resources: the only
   kustomize features the manifests use); when both ran, their outputs must agree.
2. Validates every rendered object against the Kubernetes OpenAPI schemas bundled in the
   PyPI package kubernetes-validate, strictly (unknown fields are errors): deploy/k8s for
   Kubernetes 1.27 (the first with gRPC probes), deploy/k8s/sweep for 1.29 (the first with
   backoffLimitPerIndex on by default; 1.27's schema must reject it), both for the newest
   version the package bundles.
3. Checks what schemas cannot, over both renderings together: Services select pod templates
   and name existing container ports; probes use declared ports (long-running workloads have
   readiness and liveness probes; Jobs need none); the sim Service is headless and governs the
   StatefulSet; GYRO_SIMS lists exactly the StatefulSet's pod names; every ConfigMap, key, PVC
   and Secret referenced (env, envFrom, volumes) is rendered or one of the documented
   user-created ones (the Secret gyro-token; the ConfigMap gyro-sweep with keys sweep.json and
   sweep-id: see deploy/README.md); pods run as the images' user (uid 10001); everything lands
   in one namespace. The sweep Job: Indexed, restartPolicy Never, per-index backoff, every
   $(VAR) in its args declared, its --sweep file mounted from gyro-sweep, its --out on a
   ReadWriteMany claim and per index, its learner URL a rendered Service's gRPC port, its --sim
   list GYRO_SIMS.
4. Makes sure the validator is not vacuous: a copy with an unknown field must fail the schema,
   and broken copies of the sweep Job (another --sim list, an undeclared variable, --out
   without the index) must fail the checks of 3.

Exit status 0 when all pass; prints what was checked.
"""

import copy
import os
import re
import shutil
import subprocess
import sys
import urllib.parse

import kubernetes_validate
import yaml

HERE = os.path.dirname(os.path.abspath(__file__))
# (directory, name, the oldest Kubernetes version it supports)
KUSTOMIZATIONS = [
    (HERE, "deploy/k8s", "1.27.0"),
    (os.path.join(HERE, "sweep"), "deploy/k8s/sweep", "1.29.0"),
]
# Created by the user beside the manifests (deploy/README.md), never rendered: name -> keys.
EXTERNAL_SECRETS = {"gyro-token": {"token"}}
EXTERNAL_CONFIGMAPS = {"gyro-sweep": {"sweep.json", "sweep-id"}}
LONG_RUNNING = ("Deployment", "StatefulSet", "DaemonSet")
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

    def configmap_keys(name):
        if name in by_kind.get("ConfigMap", {}):
            return set(by_kind["ConfigMap"][name].get("data", {}))
        return EXTERNAL_CONFIGMAPS.get(name)

    def secret_keys(name):
        if name in by_kind.get("Secret", {}):
            s = by_kind["Secret"][name]
            return set(s.get("data", {})) | set(s.get("stringData", {}))
        return EXTERNAL_SECRETS.get(name)

    for w in workloads:
        name = f"{w['kind']}/{w['metadata']['name']}"
        tmpl_labels = w["spec"]["template"]["metadata"].get("labels", {})
        # A Job's selector is generated (it names the Job's controller-uid).
        sel = w["spec"].get("selector", {}).get("matchLabels")
        if sel is None and w["kind"] != "Job":
            error(f"{name}: no selector")
        if any(tmpl_labels.get(k) != v for k, v in (sel or {}).items()):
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
            for kind, ref, keys_of in (("configMap", "name", configmap_keys), ("secret", "secretName", secret_keys)):
                if kind in v:
                    keys = keys_of(v[kind][ref])
                    if keys is None:
                        error(f"{name}: volume {v['name']} refers to unknown {kind} {v[kind][ref]}")
                        continue
                    for item in v[kind].get("items", []):
                        if item["key"] not in keys:
                            error(f"{name}: volume {v['name']} refers to missing key {v[kind][ref]}/{item['key']}")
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
                    # A Job's pod runs to completion: nothing routes to it, and the worker has
                    # no endpoint to probe (it exits when the learner refuses it).
                    if probe_name != "startupProbe" and w["kind"] in LONG_RUNNING:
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
                    if r["key"] not in (configmap_keys(r["name"]) or ()):
                        error(f"{name}: env {e['name']} refers to missing ConfigMap key {r['name']}/{r['key']}")
                if "secretKeyRef" in ref:
                    r = ref["secretKeyRef"]
                    keys = secret_keys(r["name"])
                    if keys is None:
                        error(f"{name}: env {e['name']} refers to unknown Secret {r['name']}")
                    elif r["key"] not in keys:
                        error(f"{name}: env {e['name']} refers to missing Secret key {r['name']}/{r['key']}")
            for ef in c.get("envFrom", []):
                r = ef.get("configMapRef")
                if r and configmap_keys(r["name"]) is None:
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

    for job in by_kind.get("Job", {}).values():
        check_sweep_job(job, by_kind, sims)


def flag_values(args, flag):
    """The values of `--flag V` and `--flag=V` in an argument list."""
    out = []
    for i, a in enumerate(args):
        if a == flag and i + 1 < len(args):
            out.append(args[i + 1])
        elif a.startswith(flag + "="):
            out.append(a[len(flag) + 1:])
    return out


def check_sweep_job(job, by_kind, sims):
    """A sweep's workers: one `gyro-server train --sweep FILE` per index (see sweep/job.yaml)."""
    name = f"Job/{job['metadata']['name']}"
    spec = job["spec"]
    pod = spec["template"]["spec"]
    if spec.get("completionMode") != "Indexed":
        error(f"{name}: completionMode must be Indexed (index I trains run I)")
    if pod.get("restartPolicy") != "Never":
        error(f"{name}: restartPolicy must be Never (podFailurePolicy needs it; a retry is a new pod)")
    if "backoffLimitPerIndex" not in spec:
        error(f"{name}: no backoffLimitPerIndex (one failing run would use up the Job's backoffLimit)")
    if spec.get("parallelism", 1) > spec.get("completions", 1):
        error(f"{name}: parallelism {spec.get('parallelism')} > completions {spec.get('completions')}")
    names = {c["name"] for c in pod["containers"]}
    for rule in spec.get("podFailurePolicy", {}).get("rules", []):
        c = rule.get("onExitCodes", {}).get("containerName")
        if c and c not in names:
            error(f"{name}: podFailurePolicy names unknown container {c}")
    volumes = {v["name"]: v for v in pod.get("volumes", [])}
    claims = by_kind.get("PersistentVolumeClaim", {})
    for c in pod["containers"]:
        args = c.get("command", []) + c.get("args", [])
        if not args or args[0] != "train" or not flag_values(args, "--sweep"):
            error(f"{name}/{c['name']}: not `train --sweep FILE …`: {args}")
            continue
        env = {e["name"]: e for e in c.get("env", [])}
        declared = set(env)
        for ef in c.get("envFrom", []):
            r = ef.get("configMapRef")
            if r:
                cm = by_kind.get("ConfigMap", {}).get(r["name"], {})
                declared |= {ef.get("prefix", "") + k for k in cm.get("data", {})}
        for a in args:
            for var in re.findall(r"\$\(([A-Za-z_][A-Za-z0-9_]*)\)", a):
                if var not in declared:
                    error(f"{name}/{c['name']}: argument {a!r} uses undeclared variable {var} "
                          "(Kubernetes would pass it on literally)")
        index = env.get("JOB_COMPLETION_INDEX", {}).get("valueFrom", {}).get("fieldRef", {}).get("fieldPath")
        if index is not None and index != "metadata.annotations['batch.kubernetes.io/job-completion-index']":
            error(f"{name}/{c['name']}: JOB_COMPLETION_INDEX is not the pod's completion index")
        for var in ("GYRO_SWEEP_ID", "GYRO_TOKEN"):
            if var not in declared and not flag_values(args, "--" + var[5:].lower().replace("_", "-")):
                error(f"{name}/{c['name']}: no {var} (nor its flag)")

        def mount_of(path):
            """The volume mount holding `path` (the longest mountPath that is a prefix)."""
            best = None
            for m in c.get("volumeMounts", []):
                mp = m["mountPath"].rstrip("/")
                if (path == mp or path.startswith(mp + "/")) and (best is None or len(mp) > len(best["mountPath"])):
                    best = m
            return best

        # The sweep file: a key of gyro-sweep (the file the sweep was started from).
        sweep = flag_values(args, "--sweep")[0]
        m = mount_of(sweep)
        cm = volumes.get(m["name"], {}).get("configMap") if m else None
        rel = sweep[len(m["mountPath"].rstrip("/")) + 1:] if m else None
        if cm is None or not any(i["path"] == rel for i in cm.get("items", [])):
            error(f"{name}/{c['name']}: --sweep {sweep} is not a file of a mounted ConfigMap's items")
        # The run directories: per sweep and index, on a ReadWriteMany claim.
        outs = flag_values(args, "--out")
        if not outs or "$(JOB_COMPLETION_INDEX)" not in outs[0] or "$(GYRO_SWEEP_ID)" not in outs[0]:
            error(f"{name}/{c['name']}: --out must name the sweep and the index "
                  "(/work/$(GYRO_SWEEP_ID)/$(JOB_COMPLETION_INDEX)), not {outs}")
        else:
            m = mount_of(outs[0])
            claim = volumes.get(m["name"], {}).get("persistentVolumeClaim", {}).get("claimName") if m else None
            if claim is None or m.get("readOnly"):
                error(f"{name}/{c['name']}: --out {outs[0]} is not on a writable PVC mount")
            elif claim in claims and "ReadWriteMany" not in claims[claim]["spec"].get("accessModes", []):
                error(f"{name}/{c['name']}: claim {claim} is not ReadWriteMany: a retried index on "
                      "another node could not resume from its checkpoint")
        # The learner: a rendered Service's gRPC port.
        urls = flag_values(args, "--learner") or [env.get("GYRO_LEARNER_URL", {}).get("value", "")]
        u = urllib.parse.urlsplit(urls[0])
        svc = by_kind.get("Service", {}).get(u.hostname or "")
        port = next((p for p in svc["spec"]["ports"] if p["port"] == u.port), None) if svc else None
        if svc is None or port is None or port.get("name") != "grpc":
            error(f"{name}/{c['name']}: learner URL {urls[0]!r} is not the gRPC port of a rendered Service")
        # The sims: the same list as the learner's.
        if flag_values(args, "--sim") != sims:
            error(f"{name}/{c['name']}: --sim {flag_values(args, '--sim')} is not GYRO_SIMS {sims}")


def collect(fn, *args):
    """The errors fn reports, without printing them or keeping them."""
    global errors, error
    saved, saved_error = errors, error
    errors = []
    error = errors.append
    try:
        fn(*args)
        return errors
    finally:
        errors, error = saved, saved_error


def main():
    sys.stdout.reconfigure(line_buffering=True)
    latest = kubernetes_validate.utils.latest_version()
    all_objs = []
    renderings = []
    for directory, label, oldest in KUSTOMIZATIONS:
        objs = own_render(directory)
        renderings.append((label, objs, oldest))
        all_objs.extend(objs)
        print(f"{label}: rendered {len(objs)} objects with validate.py's renderer: "
              + ", ".join(f"{k}/{n}" for k, _, n in map(key, objs)))
        tool, tool_objs = tool_render(directory)
        if tool:
            a = {key(o): o for o in objs}
            b = {key(o): o for o in tool_objs}
            if a != b:
                for k in sorted(set(a) | set(b)):
                    if a.get(k) != b.get(k):
                        error(f"{label}: {tool} and validate.py render {k} differently")
            else:
                print(f"{label}: {tool} renders the same {len(b)} objects")
        else:
            print(f"{label}: no kubectl or kustomize binary: validated validate.py's rendering only")

        for v in [oldest, latest]:
            for o in objs:
                try:
                    kubernetes_validate.validate(o, v, strict=True)
                except kubernetes_validate.ValidationError as e:
                    error(f"{key(o)} fails the Kubernetes {v} schema: {e.message} at {list(e.path)}")
                except kubernetes_validate.SchemaNotFoundError as e:
                    error(f"{key(o)}: no schema for Kubernetes {v}: {e}")
            print(f"{label}: schema (strict, Kubernetes {v}): {len(objs)} objects checked")

    duplicates = {k for k in map(key, all_objs) if [*map(key, all_objs)].count(k) > 1}
    if duplicates:
        error(f"objects rendered by both kustomizations: {sorted(duplicates)}")
    check_semantics(all_objs)
    print("references (rendered or documented user-created), ports, probes, selectors, "
          "GYRO_SIMS vs the StatefulSet, the sweep Job: checked")

    # The validator must reject a broken manifest.
    broken = copy.deepcopy(next(o for o in all_objs if o["kind"] == "StatefulSet"))
    broken["spec"]["template"]["spec"]["containers"][0]["readinessProbe"]["grpcc"] = {"port": 1}
    try:
        kubernetes_validate.validate(broken, KUSTOMIZATIONS[0][2], strict=True)
        error("strict validation accepted an unknown field (readinessProbe.grpcc)")
    except kubernetes_validate.ValidationError:
        print("self-test: an unknown field is rejected")
    # The sweep Job's floor is real: 1.27 has no per-index backoff, and that is all it lacks.
    job = next(o for o in all_objs if o["kind"] == "Job")
    old = KUSTOMIZATIONS[0][2]
    without = copy.deepcopy(job)
    del without["spec"]["backoffLimitPerIndex"]
    # FailIndex rules come with per-index backoff (1.29) too.
    rules = without["spec"].get("podFailurePolicy", {}).get("rules", [])
    without["spec"]["podFailurePolicy"]["rules"] = [r for r in rules if r.get("action") != "FailIndex"]
    try:
        kubernetes_validate.validate(without, old, strict=True)
        try:
            kubernetes_validate.validate(job, old, strict=True)
            error(f"the sweep Job passes the Kubernetes {old} schema: is its floor {KUSTOMIZATIONS[1][2]} still right?")
        except kubernetes_validate.ValidationError:
            print(f"self-test: Kubernetes {old}'s schema rejects the sweep Job for backoffLimitPerIndex "
                  f"and FailIndex alone: it needs {KUSTOMIZATIONS[1][2]}")
    except kubernetes_validate.ValidationError as e:
        error(f"the sweep Job without backoffLimitPerIndex and FailIndex fails the Kubernetes {old} schema "
              f"(deploy/README.md says it then works there): {e.message} at {list(e.path)}")
    # The sweep Job's checks catch what they are there for.
    others = [o for o in all_objs if o is not job]

    def mutated(f):
        j = copy.deepcopy(job)
        f(j["spec"]["template"]["spec"]["containers"][0])
        return others + [j]

    def drop_sim(c):
        i = c["args"].index("--sim")
        del c["args"][i:i + 2]

    def undeclared(c):
        c["args"][c["args"].index("--out") + 1] = "/work/$(GYRO_SWEEP)/$(JOB_COMPLETION_INDEX)"

    def no_index(c):
        c["args"][c["args"].index("--out") + 1] = "/work/$(GYRO_SWEEP_ID)"

    def wrong_token(c):
        next(e for e in c["env"] if e["name"] == "GYRO_TOKEN")["valueFrom"]["secretKeyRef"]["key"] = "tokn"

    for what, f in (("a --sim list that is not GYRO_SIMS", drop_sim),
                    ("an undeclared $(VAR)", undeclared),
                    ("--out without the index", no_index),
                    ("a missing Secret key", wrong_token)):
        if not collect(check_semantics, mutated(f)):
            error(f"self-test: the checks accept a sweep Job with {what}")
    print("self-test: sweep Jobs with another --sim list, an undeclared $(VAR), --out without "
          "the index, a missing Secret key are rejected")

    if errors:
        print(f"deploy/k8s: {len(errors)} problem(s)")
        return 1
    print("deploy/k8s: valid")
    return 0


if __name__ == "__main__":
    sys.exit(main())
