# syntax=docker/dockerfile:1
#
# MaKeGNN matching server image. Build from the repository root (the context must contain
# weights/makegnn_rootsift.safetensors, which is baked into the image):
#
#   docker build -f deploy/Dockerfile -t makegnn:0.1.0 .
#
# Stages: `deps` compiles every dependency against dummy crates (cached until a Cargo.toml,
# Cargo.lock, build.rs or proto/ change), `build` compiles the real crate, the runtime stage is
# distroless (glibc + libgcc, no shell) running as the unprivileged `nonroot` user (65532).
# No target-cpu=native: the engine picks AVX-512 / AVX2 kernels at run time, so one image runs on
# every x86-64 node. protoc is vendored by build.rs (protoc-bin-vendored): no system protoc.

ARG RUST_VERSION=1.95
ARG DEBIAN_SUITE=bookworm

FROM rust:${RUST_VERSION}-slim-${DEBIAN_SUITE} AS deps
WORKDIR /src
# Release binary without debuginfo (Cargo.toml keeps debug = 1 for local profiling) but with
# symbols, so panics still name functions. Set here once so both cargo runs fingerprint alike.
ENV CARGO_PROFILE_RELEASE_DEBUG=0 \
    CARGO_PROFILE_RELEASE_STRIP=debuginfo \
    CARGO_TERM_COLOR=never
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto ./proto
# Every workspace member's manifest (Cargo.toml [workspace] members; deploy/tests checks that
# this list matches), with stub sources: cargo must load the whole workspace.
COPY loadtest/Cargo.toml ./loadtest/
# Dummy crates with the real manifests: `cargo build` then compiles (and Docker caches) only
# the dependencies of the server and its build script. benches/engine.rs must exist because
# Cargo.toml names it.
RUN mkdir -p src benches loadtest/src \
 && echo 'fn main() {}' > src/main.rs \
 && touch src/lib.rs loadtest/src/lib.rs \
 && echo 'fn main() {}' > benches/engine.rs \
 && echo 'fn main() {}' > loadtest/src/main.rs \
 && cargo build --release --locked -p makegnn --bin makegnn \
 && rm -rf src

FROM deps AS build
COPY src ./src
# COPY keeps the context's mtimes, which can be older than the dummy build: force a rebuild of
# the crate itself (never of the dependencies).
RUN touch src/main.rs src/lib.rs \
 && cargo build --release --locked -p makegnn --bin makegnn \
 && install -D -m 0755 target/release/makegnn /out/makegnn \
 && /out/makegnn --version

FROM gcr.io/distroless/cc-debian12:nonroot AS runtime
LABEL org.opencontainers.image.title="makegnn" \
      org.opencontainers.image.description="MaKeGNN feature matching on CPUs (gRPC)" \
      org.opencontainers.image.licenses="Apache-2.0"
COPY --from=build /out/makegnn /usr/local/bin/makegnn
# Baked-in weights, world-readable (the file in a checkout may be 0600). Override by mounting
# another file and pointing MAKEGNN_WEIGHTS (or --weights) at it; see docs/deploy.md.
COPY --chmod=0444 weights/makegnn_rootsift.safetensors /opt/makegnn/weights/makegnn_rootsift.safetensors
ENV MAKEGNN_WEIGHTS=/opt/makegnn/weights/makegnn_rootsift.safetensors \
    MAKEGNN_ADDR=0.0.0.0:50051 \
    MAKEGNN_METRICS_ADDR=0.0.0.0:9464 \
    MAKEGNN_DRAIN_TIMEOUT=30s
# gRPC (Matcher, grpc.health.v1, reflection) and Prometheus /metrics.
EXPOSE 50051 9464
USER 65532:65532
ENTRYPOINT ["/usr/local/bin/makegnn"]
CMD ["serve"]
