# Scale GPU replicas on queued requests per pod (rise_queue_depth from /metrics). CPU use says
# little about a GPU server. Needs a custom-metrics adapter (e.g. prometheus-adapter) that
# exposes the Prometheus gauge rise_queue_depth as a pods metric of the same name.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: rise-serve
  labels:
    app.kubernetes.io/part-of: rise-serve
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: rise-serve
  minReplicas: 2
  maxReplicas: 6
  metrics:
    - type: Pods
      pods:
        metric:
          name: rise_queue_depth
        target:
          type: AverageValue
          averageValue: "8"
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
