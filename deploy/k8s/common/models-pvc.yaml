# The model files: filled once (e.g. with `kubectl cp` from a helper pod, or by your storage's
# own tooling) and mounted read-only by every replica. ReadOnlyMany needs a storage class
# that offers it (NFS, CephFS, most cloud file stores).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: rise-models
  labels:
    app.kubernetes.io/part-of: rise-serve
spec:
  accessModes: ["ReadOnlyMany"]
  resources:
    requests:
      storage: 5Gi
