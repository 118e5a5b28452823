# Simulator servers (gyro-server sim). A headless Service (clusterIP: None): the learner holds a
# long-lived HTTP/2 connection per sim server and shards each run's instances across them, so it
# must address every pod itself; behind a normal Service all its connections would pin to
# whichever pod the first one reached. A StatefulSet rather than a Deployment gives each pod a
# stable DNS name (sim-0.sim, sim-1.sim, …) that survives restarts and rescheduling: the learner
# takes a fixed URL list (GYRO_SIMS) and reconnects to the same name when a pod comes back.
apiVersion: v1
kind: Service
metadata:
  name: sim
  labels:
    app.kubernetes.io/name: gyro-sim
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: gyro-sim
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: sim
  labels:
    app.kubernetes.io/name: gyro-sim
spec:
  serviceName: sim
  replicas: 2
  # Sims are stateless: start and replace them all at once, not one by one.
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app.kubernetes.io/name: gyro-sim
  template:
    metadata:
      labels:
        app.kubernetes.io/name: gyro-sim
    spec:
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 10
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: sim
          image: gyro-server
          imagePullPolicy: IfNotPresent
          args: ["sim"]
          env:
            - name: GYRO_SIM_LISTEN
              value: "0.0.0.0:50051"
            - name: GYRO_SIM_BATCH_THREADS
              valueFrom:
                configMapKeyRef:
                  name: gyro-config
                  key: GYRO_SIM_BATCH_THREADS
            - name: RUST_LOG
              valueFrom:
                configMapKeyRef:
                  name: gyro-config
                  key: RUST_LOG
          ports:
            - name: grpc
              containerPort: 50051
          # gRPC health (grpc.health.v1, served by gyro-server sim); Kubernetes ≥ 1.27.
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 5
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests:
              cpu: 500m
              memory: 128Mi
            limits:
              cpu: "2"
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
