# Node drains and cluster upgrades take at most one replica away at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: rise-serve
  labels:
    app.kubernetes.io/part-of: rise-serve
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: rise-serve
