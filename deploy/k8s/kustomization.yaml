# The gyro cluster on Kubernetes (≥ 1.27: gRPC probes): one learner (Deployment, PVC, Service)
# and simulator servers (StatefulSet behind a headless Service). Render and apply:
#
#   kubectl apply -f deploy/k8s/namespace.yaml
#   kubectl -n gyro create secret generic gyro-token --from-literal=token=$(openssl rand -hex 16)
#   kubectl apply -k deploy/k8s
#
# Validated offline by deploy/k8s/validate.sh (see deploy/README.md). validate.py renders this
# file itself where no kustomize is installed: it supports the fields used here (namespace,
# labels, resources, images) and refuses others.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: gyro
labels:
  - pairs:
      app.kubernetes.io/part-of: gyro
    includeSelectors: false
resources:
  - namespace.yaml
  - config.yaml
  - sim.yaml
  - learner.yaml
# Point these at your registry (kustomize edit set image gyro-server=REGISTRY/gyro-server:TAG).
images:
  - name: gyro-server
    newName: gyro-server
    newTag: local
