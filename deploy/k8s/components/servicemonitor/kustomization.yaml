# Prometheus Operator scraping. Needs the monitoring.coreos.com CRDs in the cluster, so it is a
# component that an overlay opts into; the base keeps the prometheus.io/* pod annotations for
# annotation-based scraping.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
resources:
  - servicemonitor.yaml
