# Local multi-replica setup: N matching servers behind Envoy (gRPC-aware, per-request round
# robin over HTTP/2, active gRPC health checks), Prometheus scraping every replica and Envoy.
#
#   docker compose -f deploy/compose.yaml up --build --scale makegnn=3
#   # clients: localhost:50051 (Envoy); Prometheus: http://localhost:9090; Envoy admin: :9901
#
# Replicas publish no ports: Envoy and Prometheus find them through the Compose DNS name
# `makegnn`, which resolves to every replica's address.
name: makegnn

services:
  makegnn:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: makegnn:0.1.0
    environment:
      MAKEGNN_ADDR: "0.0.0.0:50051"
      MAKEGNN_METRICS_ADDR: "0.0.0.0:9464"
      # Keep equal to the CPU limit below (one single-threaded worker per CPU).
      MAKEGNN_WORKERS: "${MAKEGNN_CPUS:-2}"
      MAKEGNN_THREADS_PER_WORKER: "1"
      MAKEGNN_DRAIN_TIMEOUT: "30s"
      MAKEGNN_LOG: "info"
      # To serve other weights without rebuilding, mount them and point MAKEGNN_WEIGHTS there:
      # MAKEGNN_WEIGHTS: /weights/makegnn_rootsift.safetensors
    # volumes:
    #   - ../weights:/weights:ro
    expose:
      - "50051"
      - "9464"
    deploy:
      replicas: ${MAKEGNN_REPLICAS:-3}
      resources:
        limits:
          cpus: "${MAKEGNN_CPUS:-2}"
          memory: 3g
    # Above the drain timeout, so `docker compose down` lets in-flight requests finish.
    stop_grace_period: 40s
    read_only: true
    security_opt:
      - no-new-privileges:true
    cap_drop:
      - ALL
    restart: unless-stopped

  envoy:
    image: envoyproxy/envoy:v1.34-latest
    command: ["envoy", "-c", "/etc/envoy/envoy.yaml", "--log-level", "info"]
    volumes:
      - ./envoy/envoy.yaml:/etc/envoy/envoy.yaml:ro
    ports:
      - "50051:8080"
      - "9901:9901"
    depends_on:
      - makegnn
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v3.5.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.retention.time=2d
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      - "9090:9090"
    depends_on:
      - makegnn
      - envoy
    restart: unless-stopped
