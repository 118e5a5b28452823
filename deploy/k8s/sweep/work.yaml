# The sweep workers' run directories, /work/SWEEP_ID/INDEX: checkpoints every `checkpoint_every`
# updates, metrics.jsonl, report.json. ReadWriteMany, so that an index the Job retries on another
# node resumes from its latest checkpoint instead of starting over; it needs a storage class that
# offers it (NFS, CephFS, EFS, Filestore, Azure Files, …): set storageClassName below, or make
# that class the default. It outlives the Job (one directory per sweep id): delete old sweeps'
# directories, or the claim, when their runs are no longer needed — the learner keeps its own
# copy of every run's events and final report.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: sweep-work
  labels:
    app.kubernetes.io/name: gyro-sweep-worker
spec:
  accessModes: ["ReadWriteMany"]
  # storageClassName: nfs-client
  resources:
    requests:
      storage: 20Gi
