# One Zenoh router (rise-router), restarted by Kubernetes if it dies; robots and replicas
# reconnect to it through the Service. For a router mesh see docs/deploy.md.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: rise-router
  labels:
    app.kubernetes.io/name: rise-router
    app.kubernetes.io/part-of: rise-serve
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: rise-router
  template:
    metadata:
      labels:
        app.kubernetes.io/name: rise-router
        app.kubernetes.io/part-of: rise-serve
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: router
          image: rise-serve:cpu
          command: ["rise-router"]
          args: ["--config", "/etc/rise-serve/zenoh/router.json5"]
          ports:
            - name: zenoh
              containerPort: 7447
          readinessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 10
          resources:
            requests:
              cpu: 250m
              memory: 128Mi
            limits:
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: zenoh-config
              mountPath: /etc/rise-serve/zenoh
              readOnly: true
      volumes:
        - name: zenoh-config
          configMap:
            name: rise-zenoh
---
apiVersion: v1
kind: Service
metadata:
  name: rise-router
  labels:
    app.kubernetes.io/name: rise-router
    app.kubernetes.io/part-of: rise-serve
spec:
  # LoadBalancer so robots outside the cluster can reach it; ClusterIP if they are inside.
  type: LoadBalancer
  selector:
    app.kubernetes.io/name: rise-router
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
