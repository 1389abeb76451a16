# rise-serve replicas on CPU nodes. Each replica connects to the router in client mode and
# announces itself with a liveliness token; fleet clients spread robots over the replicas
# (docs/deploy.md). HTTP clients reach the same pods through the rise-serve Service.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: rise-serve
  labels:
    app.kubernetes.io/name: rise-serve
    app.kubernetes.io/part-of: rise-serve
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: rise-serve
  # Rolling update: a new pod must be ready (warmed up) before an old one is told to drain.
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: rise-serve
        app.kubernetes.io/part-of: rise-serve
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM drains (token withdrawn, /readyz 503, admitted requests finish); leave it time.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      # In client mode rise-serve stops (exit 2) when the router cannot be reached, and on a first
      # apply the router may still be starting: wait for its port rather than crash-loop into a
      # backoff of minutes. The same image, so nothing more to pull.
      initContainers:
        - name: wait-for-router
          image: rise-serve:cpu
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
          image: rise-serve:cpu
          args:
            - "--ckpt"
            - "/models/model.rise"
            - "--zenoh-connect"
            - "tcp/rise-router:7447"
            - "--key-prefix"
            - "rise/policy"
            - "--threads"
            - "2"
            # keep answering 'overloaded' (and /readyz 503) 5 s after SIGTERM, while the
            # Service's endpoints catch up, before the listener closes
            - "--drain-grace-s"
            - "5"
            # the container is the server's own cgroup: the model runs only when no request,
            # refusal or health check wants a core (docs/protocol.md, "Admission")
            - "--compute-priority"
            - "idle"
          env:
            - name: RISE_SERVE_TOKEN
              valueFrom:
                secretKeyRef:
                  name: rise-serve-token
                  key: token
            - name: RISE_SERVE_CACHE
              value: /var/cache/rise-serve
            # the root filesystem is read-only; anything that wants a home directory gets /tmp
            - name: HOME
              value: /tmp
          ports:
            - name: http
              containerPort: 8000
          # HTTP answers within seconds (/healthz 200, /readyz 503 "starting"); a raw checkpoint
          # is exported to ONNX first (about a minute on a small CPU node), so the startup probe
          # gives the process 5 minutes before liveness applies.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            failureThreshold: 60
          # /readyz is 503 until warmed up and while draining: no HTTP traffic then.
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
              cpu: "2"
              memory: 3Gi
            limits:
              cpu: "4"
              memory: 6Gi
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
        # Per pod: a rise-export bundle in /models needs no cache; a raw checkpoint is exported here.
        - name: cache
          emptyDir:
            sizeLimit: 4Gi
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
