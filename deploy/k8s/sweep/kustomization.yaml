# Workers of one external sweep, as a Kubernetes Indexed Job (≥ 1.29: backoffLimitPerIndex):
# index I runs `gyro-server train --sweep FILE --index I` and reports run I to the learner of
# ../ (the default kustomization, applied first). Not part of ../kustomization.yaml: a Job
# belongs to one sweep, is created after `gyroctl sweeps start` gave the sweep's id and run
# count, and is deleted when the sweep is done. Step by step: deploy/README.md, "Sweeps on a
# cluster".
#
#   kubectl -n gyro create configmap gyro-sweep --from-file=sweep.json=FILE --from-literal=sweep-id=sweep-N
#   kubectl kustomize deploy/k8s/sweep | sed "s/^  completions: 4$/  completions: RUNS/" | kubectl apply -f -
#
# Uses from ../: the Service learner, the sims (sim-0.sim, …), the ConfigMap gyro-config; from
# the user: the Secret gyro-token and the ConfigMap gyro-sweep. Validated by ../validate.sh.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: gyro
labels:
  - pairs:
      app.kubernetes.io/part-of: gyro
    includeSelectors: false
resources:
  - work.yaml
  - job.yaml
# The same image as ../ (kustomize edit set image gyro-server=REGISTRY/gyro-server:TAG).
images:
  - name: gyro-server
    newName: gyro-server
    newTag: local
