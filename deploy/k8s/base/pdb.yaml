# Voluntary disruptions (node drains, upgrades) take at most one pod at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: makegnn
  labels:
    app.kubernetes.io/name: makegnn
    app.kubernetes.io/component: matcher
spec:
  maxUnavailable: 1
  # Pods that never became ready (e.g. stuck in warm-up) may be evicted regardless.
  unhealthyPodEvictionPolicy: AlwaysAllow
  selector:
    matchLabels:
      app.kubernetes.io/name: makegnn
