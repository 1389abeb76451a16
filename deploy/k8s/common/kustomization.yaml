# What both variants share: the token and Zenoh config, the model volume, the router, the
# HTTP Service and the disruption budget. Apply a variant, not this folder alone:
#   kubectl apply -k deploy/k8s/cpu      or      kubectl apply -k deploy/k8s/gpu
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - config.yaml
  - models-pvc.yaml
  - router.yaml
  - service.yaml
  - pdb.yaml
