# Headless Service: DNS returns every ready pod's IP, so gRPC clients with a round_robin policy
# (dns:///makegnn.<namespace>.svc.cluster.local:50051) open one HTTP/2 connection per pod and
# spread requests over them. A ClusterIP Service would balance connections, not requests, and
# one long-lived HTTP/2 connection would pin a client to one pod (docs/deploy.md).
apiVersion: v1
kind: Service
metadata:
  name: makegnn
  labels:
    app.kubernetes.io/name: makegnn
    app.kubernetes.io/component: matcher
spec:
  clusterIP: None
  # Only pods that passed the readiness probe (warmed up, not draining) are published.
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: makegnn
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9464
      targetPort: metrics
      protocol: TCP
      appProtocol: http
