# One external sweep's workers: index I trains run I of the sweep file (the ConfigMap
# gyro-sweep, key sweep.json: the very file the sweep was started from — the learner refuses a
# run whose spec differs, INVALID_ARGUMENT) and reports it to the learner as run I of the sweep
# gyro-sweep/sweep-id (ClaimSweepRun, ReportMetrics, FinishSweepRun; the token from the Secret
# gyro-token).
#
# Set `completions` to the sweep's run count (`total_runs` of `gyroctl --json sweeps show ID`):
# an index past the last run fails (exit 2, "--index I is outside the sweep"). `parallelism` is
# how many runs train at once.
#
# Failures: each index is retried on its own (backoffLimitPerIndex, Kubernetes ≥ 1.29, where the
# feature is beta and on by default; GA in 1.33), in a new pod, possibly on another node; with
# the run directories on the ReadWriteMany claim sweep-work the new pod resumes from the run's
# latest checkpoint and the learner drops the events measured after it. One run that keeps
# failing does not stop the others (the Job ends Failed, listing it in status.failedIndexes).
# Evictions, preemptions and node drains (the DisruptionTarget condition) do not count as
# failures. On a cluster older than 1.29 replace backoffLimitPerIndex with `backoffLimit: 12`:
# that limit counts the failures of all indices together, so a few bad runs can fail the whole
# Job (and its running pods are then stopped).
apiVersion: batch/v1
kind: Job
metadata:
  name: gyro-sweep
  labels:
    app.kubernetes.io/name: gyro-sweep-worker
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 2
  backoffLimitPerIndex: 3
  podFailurePolicy:
    rules:
      # Exit status 3: the learner refused this worker for good (token, unknown sweep, another
      # sweep file, the run stopped): retrying the index cannot help.
      - action: FailIndex
        onExitCodes:
          containerName: worker
          operator: In
          values: [3]
      # A pod evicted, preempted or on a drained node: retry it without using up the index's
      # backoff limit.
      - action: Ignore
        onPodConditions:
          - type: DisruptionTarget
            status: "True"
  template:
    metadata:
      labels:
        app.kubernetes.io/name: gyro-sweep-worker
    spec:
      # podFailurePolicy needs Never: a failed worker is replaced by a new pod (the kubelet does
      # not restart it in place), which claims the run again from its latest checkpoint.
      restartPolicy: Never
      automountServiceAccountToken: false
      # On SIGTERM a worker stops at its next update (the run resumes from its latest checkpoint
      # at the next try); a killed one loses at most `checkpoint_every` updates.
      terminationGracePeriodSeconds: 10
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # The claim's files belong to gid 10001 (where the volume plugin applies fsGroup; on NFS
        # make the export writable by uid/gid 10001).
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: worker
          image: gyro-server
          imagePullPolicy: IfNotPresent
          # The online phase steps on the cluster's sims (one --sim per pod of StatefulSet/sim:
          # keep in step with GYRO_SIMS in ../config.yaml; validate.sh checks it). Offline-only
          # runs never use them.
          args:
            - train
            - --sweep
            - /sweep/sweep.json
            - --out
            - /work/$(GYRO_SWEEP_ID)/$(JOB_COMPLETION_INDEX)
            - --sim
            - http://sim-0.sim:50051
            - --sim
            - http://sim-1.sim:50051
          workingDir: /work
          env:
            # The run: the Job controller sets the same variable; declared here so that the
            # $(JOB_COMPLETION_INDEX) above visibly resolves.
            - name: JOB_COMPLETION_INDEX
              valueFrom:
                fieldRef:
                  fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
            - name: GYRO_LEARNER_URL
              value: http://learner:50052
            - name: GYRO_SWEEP_ID
              valueFrom:
                configMapKeyRef:
                  name: gyro-sweep
                  key: sweep-id
            - name: GYRO_TOKEN
              valueFrom:
                secretKeyRef:
                  name: gyro-token
                  key: token
            # The run's `worker` on the learner: the pod (gyro-sweep-I-xxxxx).
            - name: GYRO_WORKER
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: RUST_LOG
              valueFrom:
                configMapKeyRef:
                  name: gyro-config
                  key: RUST_LOG
          # One run's training: one thread per matmul (RAYON_NUM_THREADS=1, the binary's
          # default) and the algorithm's own update threads.
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: sweep
              mountPath: /sweep
              readOnly: true
            - name: work
              mountPath: /work
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: sweep
          configMap:
            name: gyro-sweep
            items:
              - key: sweep.json
                path: sweep.json
        - name: work
          persistentVolumeClaim:
            claimName: sweep-work
        - name: tmp
          emptyDir: {}
