# Prometheus for deploy/compose.yaml: every makegnn replica (DNS service discovery over the
# Compose name, one target per replica) and Envoy's own statistics.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: makegnn
    metrics_path: /metrics
    dns_sd_configs:
      - names: [makegnn]
        type: A
        port: 9464
        refresh_interval: 15s

  - job_name: envoy
    metrics_path: /stats/prometheus
    static_configs:
      - targets: ["envoy:9901"]
