# A Zenoh router, two rise-serve replicas behind it, and a rise-load job that drives them.
#   cd deploy && RISE_MODEL=policy_last.ckpt docker compose up --build
# Models come from ./models (read-only), recorded frames for the load job from ./frames.
# The token is optional: put RISE_SERVE_TOKEN=... into deploy/rise-serve.env to require one.
name: rise-serve

x-replica: &replica
  image: rise-serve:cpu
  build:
    context: ..
    dockerfile: deploy/docker/Dockerfile.cpu
  # The image's entrypoint serves HTTP on :8000 (its health check reads /readyz there);
  # connecting to the router without listening puts Zenoh in client mode. Both replicas
  # serve the same model, so they share its key prefix (rise/<model-name>).
  command:
    - "--ckpt"
    - "/models/${RISE_MODEL:-policy_last.ckpt}"
    - "--zenoh-connect"
    - "tcp/router:7447"
    # the container is the server's own cgroup: the model runs only when no request, refusal or
    # health check wants a core (docs/protocol.md, "Admission")
    - "--compute-priority"
    - "idle"
  env_file:
    - path: ./rise-serve.env
      required: false
  depends_on:
    router:
      condition: service_healthy
  # SIGTERM drains: the replica withdraws its liveliness token, finishes admitted requests, exits 0.
  stop_signal: SIGTERM
  stop_grace_period: 45s
  restart: unless-stopped

services:
  router:
    image: rise-serve:cpu
    entrypoint: ["rise-router"]
    command: ["--config", "/etc/rise-serve/zenoh/router.json5"]
    volumes:
      - ./zenoh:/etc/rise-serve/zenoh:ro
    ports:
      - "7447:7447"
    # The image's health check is rise-serve's /readyz; a router only has to accept connections.
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2).close()"]
      interval: 5s
      timeout: 3s
      retries: 5
    restart: unless-stopped

  serve-a:
    <<: *replica
    volumes:
      - ./models:/models:ro
      - cache-a:/var/cache/rise-serve
    ports:
      - "8001:8000"

  serve-b:
    <<: *replica
    volumes:
      - ./models:/models:ro
      - cache-b:/var/cache/rise-serve
    ports:
      - "8002:8000"

  load:
    image: rise-serve:cpu
    entrypoint: ["rise-load"]
    command:
      - "--frames"
      - "/data/frames"
      - "--transport"
      - "fleet"  # each robot on its own replica; "zenoh" through the router would load one replica
      - "--server"
      - "tcp/router:7447"
      - "--robots"
      - "8"
      - "--hz"
      - "5"
      - "--duration"
      - "60"
      - "--report"
      - "/out/report.json"
    env_file:
      - path: ./rise-serve.env
        required: false
    volumes:
      - ./frames:/data/frames:ro
      - load-report:/out
    # not a server: no /readyz to check
    healthcheck:
      disable: true
    depends_on:
      serve-a:
        condition: service_healthy
      serve-b:
        condition: service_healthy
    restart: "no"

volumes:
  # One export cache per replica, so two first starts never write the same cache entry.
  cache-a:
  cache-b:
  load-report:
