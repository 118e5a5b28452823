# The learner (gyro-server learner): gRPC on 50052, HTTP API + dashboard + /metrics on 8080, the
# run store (SQLite, checkpoints) on a PersistentVolumeClaim. One replica, Recreate: the store is
# one SQLite file on a ReadWriteOnce volume; an interrupted run resumes from its last
# checkpoint in the new pod. The token comes from the Secret gyro-token (key: token), created
# beside these manifests (see deploy/README.md), never committed.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: learner-data
  labels:
    app.kubernetes.io/name: gyro-learner
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 10Gi
---
apiVersion: v1
kind: Service
metadata:
  name: learner
  labels:
    app.kubernetes.io/name: gyro-learner
spec:
  selector:
    app.kubernetes.io/name: gyro-learner
  ports:
    - name: http
      port: 8080
      targetPort: http
    - name: grpc
      port: 50052
      targetPort: grpc
      appProtocol: grpc
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: learner
  labels:
    app.kubernetes.io/name: gyro-learner
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: gyro-learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: gyro-learner
      annotations:
        # For a Prometheus that discovers pods by annotation.
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      # Runs are interrupted on SIGTERM (within 10 s) and resume at the next start.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # On a cluster with GPU nodes, schedule the learner there, e.g.:
      # nodeSelector: {nvidia.com/gpu.present: "true"}
      containers:
        - name: learner
          image: gyro-server
          imagePullPolicy: IfNotPresent
          args: ["learner"]
          env:
            - name: GYRO_LEARNER_LISTEN
              value: "0.0.0.0:50052"
            - name: GYRO_HTTP
              value: "0.0.0.0:8080"
            - name: GYRO_DATA
              value: /data
            - name: GYRO_TOKEN
              valueFrom:
                secretKeyRef:
                  name: gyro-token
                  key: token
          envFrom:
            - configMapRef:
                name: gyro-config
          ports:
            - name: grpc
              containerPort: 50052
            - name: http
              containerPort: 8080
          # Opening the store (and resuming runs) happens before the listeners bind.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50052
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "8"
              memory: 8Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: learner-data
        - name: tmp
          emptyDir: {}
