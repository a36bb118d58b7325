# gantrack-serve: multi-stage build.
#   builder: compiles the release binary (protox compiles the protos: no protoc needed).
#   runtime: a slim Debian with the binary and the shipped models, as a non-root user.
#
#   docker build -f deploy/Dockerfile -t gantrack:latest .
#
# BUILDER may name an image that already holds /src/target/release/gantrack-serve
# (deploy/podman-smoke.sh uses that to package a host-built binary without
# compiling again); BASE selects the runtime base image.
ARG RUST_IMAGE=rust:1.95-slim-bookworm
ARG BASE=debian:bookworm-slim
ARG BUILDER=builder

FROM ${RUST_IMAGE} AS builder
WORKDIR /src
COPY Cargo.toml Cargo.lock build.rs rustfmt.toml ./
COPY .cargo .cargo
COPY proto proto
COPY src src
COPY crates crates
COPY examples examples
RUN cargo build --release --locked --bin gantrack-serve \
    && strip target/release/gantrack-serve

FROM ${BUILDER} AS binary

FROM ${BASE} AS runtime
RUN useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin gantrack
COPY --from=binary /src/target/release/gantrack-serve /usr/local/bin/gantrack-serve
COPY models /app/models
WORKDIR /app
ENV GANTRACK_GRPC_ADDR=0.0.0.0:50051 \
    GANTRACK_HTTP_ADDR=0.0.0.0:8080 \
    GANTRACK_MODELS_DIR=/app/models \
    GANTRACK_LOG_FORMAT=json \
    RAYON_NUM_THREADS=1
USER 10001
EXPOSE 50051 8080
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/gantrack-serve"]
