apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: makegnn
  labels:
    app.kubernetes.io/name: makegnn
    app.kubernetes.io/component: matcher
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: makegnn
  endpoints:
    # The Service's "metrics" port (9464); every pod behind the headless Service is a target
    # and gets `namespace` and `pod` labels, which prometheus-adapter maps back to pods.
    - port: metrics
      path: /metrics
      interval: 15s
      scrapeTimeout: 10s
