# Replaces the HPA's metrics: queue time per pod (custom metric from prometheus-adapter) with
# CPU kept as a floor. The HPA takes the largest replica count any metric asks for.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: makegnn
spec:
  metrics:
    - type: Pods
      pods:
        metric:
          # rate(makegnn_queue_duration_seconds_sum) / rate(makegnn_queue_duration_seconds_count)
          # per pod over 2 minutes: the mean queue wait, in seconds.
          name: makegnn_queue_duration_seconds_mean
        target:
          type: AverageValue
          # 50 ms mean wait per pod.
          averageValue: 50m
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 85
