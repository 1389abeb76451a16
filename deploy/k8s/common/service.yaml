# HTTP to the replicas: kube-proxy spreads connections over the ready pods (the readiness
# probe on /readyz keeps starting and draining pods out). Also the /metrics scrape target.
apiVersion: v1
kind: Service
metadata:
  name: rise-serve
  labels:
    app.kubernetes.io/name: rise-serve
    app.kubernetes.io/part-of: rise-serve
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: rise-serve
  ports:
    - name: http
      port: 8000
      targetPort: http
