# Helm values for prometheus-community/prometheus-adapter (not a Kubernetes object; not part of
# the kustomization): exposes makegnn_queue_duration_seconds_mean per pod on
# custom.metrics.k8s.io for the HPA in hpa-patch.yaml.
#
#   helm upgrade --install prometheus-adapter prometheus-community/prometheus-adapter \
#     -n monitoring -f deploy/k8s/components/hpa-queue-time/prometheus-adapter-values.yaml
#
# Check it with:
#   kubectl get --raw "/apis/custom.metrics.k8s.io/v1beta1/namespaces/makegnn/pods/*/makegnn_queue_duration_seconds_mean"
prometheus:
  url: http://prometheus-operated.monitoring.svc
  port: 9090
rules:
  default: false
  custom:
    - seriesQuery: 'makegnn_queue_duration_seconds_count{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: "namespace"}
          pod: {resource: "pod"}
      name:
        matches: "^makegnn_queue_duration_seconds_count$"
        as: "makegnn_queue_duration_seconds_mean"
      # Mean queue wait over 2 minutes; an idle pod (no requests) reports 0, not NaN.
      metricsQuery: |
        (
          sum by (<<.GroupBy>>) (rate(makegnn_queue_duration_seconds_sum{<<.LabelMatchers>>}[2m]))
          /
          clamp_min(sum by (<<.GroupBy>>) (rate(makegnn_queue_duration_seconds_count{<<.LabelMatchers>>}[2m])), 1e-9)
        )
    # Also available for dashboards or a second HPA metric: requests waiting in the queue.
    - seriesQuery: 'makegnn_queue_depth{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: "namespace"}
          pod: {resource: "pod"}
      name:
        matches: "^makegnn_queue_depth$"
        as: "makegnn_queue_depth"
      metricsQuery: 'max by (<<.GroupBy>>) (makegnn_queue_depth{<<.LabelMatchers>>})'
