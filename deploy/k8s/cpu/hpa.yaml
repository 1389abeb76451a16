# Scale the CPU replicas on CPU use. Inference saturates the cores it is given, so 70 % of
# the request means the batches are filling up; new replicas take robots from the others as
# soon as their liveliness token appears.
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
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    # Removing a replica moves its robots; do it slowly.
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
