#!/usr/bin/env bash
# Offline validation of the Kubernetes manifests (no cluster needed): installs the PyPI package
# kubernetes-validate (bundled OpenAPI schemas; with PyYAML) into a virtual environment under
# target/deploy/, then runs validate.py: render (kubectl kustomize when installed, and
# validate.py's own renderer), strict schema validation for Kubernetes 1.27 and the newest
# bundled version, and cross-reference checks. See validate.py for the list.
set -euo pipefail
cd "$(dirname "$0")/../.."
venv=${CARGO_TARGET_DIR:-target}/deploy/k8s-venv
if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c 'import kubernetes_validate, yaml' 2>/dev/null; then
    rm -rf "$venv"
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet --disable-pip-version-check 'kubernetes-validate==1.37.0'
fi
exec "$venv/bin/python" deploy/k8s/validate.py
