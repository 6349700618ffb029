# Variant: scale on the time requests wait in the queue instead of (or besides) CPU.
# Needs Prometheus scraping the pods (component servicemonitor or the pod annotations) and
# prometheus-adapter serving the custom metrics API with the rule in
# prometheus-adapter-values.yaml (Helm values of the prometheus-community chart).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - path: hpa-patch.yaml
    target:
      kind: HorizontalPodAutoscaler
      name: makegnn
