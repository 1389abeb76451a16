# The access token every replica requires (RISE_SERVE_TOKEN). Not in any kustomization, so
# `kubectl apply -k` never replaces a real token with this placeholder. Create it once:
#   kubectl create secret generic rise-serve-token --from-literal=token="$(python -c 'import secrets; print(secrets.token_urlsafe(32))')"
# or edit the value below and `kubectl apply -f deploy/k8s/token-secret.example.yaml`.
# Pods do not start without it (the secretKeyRef is not optional): no token, no open server.
apiVersion: v1
kind: Secret
metadata:
  name: rise-serve-token
  labels:
    app.kubernetes.io/part-of: rise-serve
type: Opaque
stringData:
  token: change-me
