apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: makegnn
spec:
  minReplicas: 3
  maxReplicas: 20
