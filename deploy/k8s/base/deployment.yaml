# The matching server. Worker threads follow the CPU limit (MAKEGNN_WORKERS from the downward
# API), requests == limits (Guaranteed QoS; with the static CPU manager policy and an integer
# CPU count the pod gets whole cores), readiness turns on only after the model has warmed up.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: makegnn
  labels:
    app.kubernetes.io/name: makegnn
    app.kubernetes.io/component: matcher
spec:
  # Initial size only: the HorizontalPodAutoscaler owns the replica count afterwards.
  replicas: 2
  revisionHistoryLimit: 5
  # A new pod must stay ready this long before the rollout moves on.
  minReadySeconds: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  selector:
    matchLabels:
      app.kubernetes.io/name: makegnn
  template:
    metadata:
      labels:
        app.kubernetes.io/name: makegnn
        app.kubernetes.io/component: matcher
      annotations:
        # For Prometheus setups that discover pods by annotation (no operator).
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      # preStop sleep (5 s) + drain (MAKEGNN_DRAIN_TIMEOUT, 30 s) + margin for the exit.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 65532
        runAsGroup: 65532
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: makegnn
      containers:
        - name: makegnn
          image: makegnn:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9464
              protocol: TCP
          env:
            - name: MAKEGNN_ADDR
              value: "0.0.0.0:50051"
            - name: MAKEGNN_METRICS_ADDR
              value: "0.0.0.0:9464"
            # One single-threaded worker per CPU of the limit (the fastest layout on few cores).
            # divisor 1 rounds a fractional limit up, so keep limits.cpu an integer.
            - name: MAKEGNN_WORKERS
              valueFrom:
                resourceFieldRef:
                  containerName: makegnn
                  resource: limits.cpu
                  divisor: "1"
            - name: MAKEGNN_THREADS_PER_WORKER
              value: "1"
            - name: MAKEGNN_DRAIN_TIMEOUT
              value: "30s"
            # Close each client connection (HTTP/2 GOAWAY, 30 s grace for in-flight calls)
            # after this age, so that clients re-resolve the headless Service and spread over
            # pods added since they connected (docs/deploy.md).
            - name: MAKEGNN_MAX_CONNECTION_AGE
              value: "5m"
            - name: MAKEGNN_LOG
              value: "info"
          resources:
            requests:
              cpu: "2"
              memory: 3Gi
            limits:
              cpu: "2"
              memory: 3Gi
          # All probes are native gRPC probes against grpc.health.v1 on the gRPC port. The
          # server reports NOT_SERVING until every worker has run its warm-up forward, and
          # again from the start of a drain.
          startupProbe:
            grpc:
              port: 50051
              service: makegnn.v1.Matcher
            periodSeconds: 2
            timeoutSeconds: 2
            # Up to 2 minutes for loading and warming up the model.
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
              service: makegnn.v1.Matcher
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
            successThreshold: 1
          livenessProbe:
            grpc:
              port: 50051
              service: ""
            periodSeconds: 10
            # Generous: workers use the whole CPU limit under load and the I/O threads that
            # answer health checks share it.
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            # Keep serving while the endpoint removal reaches kube-proxy, DNS and proxies;
            # SIGTERM (and the drain) comes after. Native sleep action: Kubernetes >= 1.30.
            preStop:
              sleep:
                seconds: 5
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
