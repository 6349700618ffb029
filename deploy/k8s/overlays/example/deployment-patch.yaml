# Bigger pods: the CPU limit sets MAKEGNN_WORKERS (4 single-threaded workers); memory grows
# with the workers (each keeps buffers for the largest pair it has seen).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: makegnn
spec:
  template:
    spec:
      containers:
        - name: makegnn
          resources:
            requests:
              cpu: "4"
              memory: 6Gi
            limits:
              cpu: "4"
              memory: 6Gi
          env:
            - name: MAKEGNN_MAX_QUEUED_REQUESTS
              value: "512"
