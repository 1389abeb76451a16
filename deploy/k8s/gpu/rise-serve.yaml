# rise-serve replicas on GPU nodes: one GPU each. The same names and labels as the CPU
# variant, so the Service, the disruption budget and the fleet clients do not change.
# Needs the NVIDIA device plugin (it provides the nvidia.com/gpu resource).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: rise-serve
  labels:
    app.kubernetes.io/name: rise-serve
    app.kubernetes.io/part-of: rise-serve
    rise-serve/variant: gpu
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: rise-serve
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # a GPU node rarely has a spare GPU for a surge pod: replace one pod at a time instead
      maxSurge: 0
      maxUnavailable: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: rise-serve
        app.kubernetes.io/part-of: rise-serve
        rise-serve/variant: gpu
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      # In client mode rise-serve stops (exit 2) when the router cannot be reached, and on a first
      # apply the router may still be starting: wait for its port rather than crash-loop into a
      # backoff of minutes. The same image, so nothing more to pull.
      initContainers:
        - name: wait-for-router
          image: rise-serve:cuda
          command:
            - python
            - -c
            - |
              import socket, sys, time
              host, port = sys.argv[1], int(sys.argv[2])
              while True:
                  try:
                      socket.create_connection((host, port), timeout=2).close()
                      break
                  except OSError:
                      print(f"waiting for the router at {host}:{port}", flush=True)
                      time.sleep(2)
            - rise-router
            - "7447"
          resources:
            requests:
              cpu: 10m
              memory: 32Mi
            limits:
              memory: 64Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
      containers:
        - name: rise-serve
          image: rise-serve:cuda
          # the image's entrypoint already adds --device cuda
          args:
            - "--ckpt"
            - "/models/model.rise"
            - "--zenoh-connect"
            - "tcp/rise-router:7447"
            - "--key-prefix"
            - "rise/policy"
            - "--max-batch"
            - "16"
            # keep answering 'overloaded' (and /readyz 503) 5 s after SIGTERM, while the
            # Service's endpoints catch up, before the listener closes
            - "--drain-grace-s"
            - "5"
            # the container is the server's own cgroup: the model runs only when no request,
            # refusal or health check wants a core (docs/protocol.md, "Admission")
            - "--compute-priority"
            - "idle"
            - "--queue"
            - "64"
          env:
            - name: RISE_SERVE_TOKEN
              valueFrom:
                secretKeyRef:
                  name: rise-serve-token
                  key: token
            - name: RISE_SERVE_CACHE
              value: /var/cache/rise-serve
            - name: HOME
              value: /tmp
          ports:
            - name: http
              containerPort: 8000
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          resources:
            requests:
              cpu: "4"
              memory: 8Gi
              nvidia.com/gpu: 1
            limits:
              memory: 16Gi
              nvidia.com/gpu: 1
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
            - name: cache
              mountPath: /var/cache/rise-serve
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: rise-models
            readOnly: true
        - name: cache
          emptyDir:
            sizeLimit: 4Gi
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
