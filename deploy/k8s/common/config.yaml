# The router's Zenoh config. (The access token's Secret is not part of the kustomization, so
# applying it never overwrites a real token: see ../token-secret.example.yaml.)
apiVersion: v1
kind: ConfigMap
metadata:
  name: rise-zenoh
  labels:
    app.kubernetes.io/part-of: rise-serve
data:
  # the same as deploy/zenoh/router.json5
  router.json5: |
    {
      mode: "router",
      listen: { endpoints: ["tcp/0.0.0.0:7447"] },
      connect: { endpoints: [] },
      scouting: { multicast: { enabled: false }, gossip: { enabled: false } },
      transport: { unicast: { max_sessions: 1000 } },
    }
