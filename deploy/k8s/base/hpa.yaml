# Scale on CPU: matching is CPU-bound and every worker keeps its core busy while requests queue.
# A variant on queue time (Prometheus metrics through prometheus-adapter) is the component
# deploy/k8s/components/hpa-queue-time.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: makegnn
  labels:
    app.kubernetes.io/name: makegnn
    app.kubernetes.io/component: matcher
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: makegnn
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Percent
          value: 100
          periodSeconds: 30
    scaleDown:
      # New pods need their warm-up; do not flap.
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
