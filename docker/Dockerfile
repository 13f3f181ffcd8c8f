# syntax=docker/dockerfile:1
# ratebench's service in a container, on its virtual bench: `ratebench run --virtual`.
#
# Build from the repository root (compose.yaml does):
#   docker build -f docker/Dockerfile -t ratebench:local .
# Run: the service listens on 0.0.0.0:9187 inside the container; bound off loopback it requires
# a token, read from the file /run/secrets/ratebench_token (a compose secret; see README.md here).

# ---- build ----
FROM rust:1-bookworm AS builder
WORKDIR /src
COPY . .
# The cache mounts keep the crates.io downloads and the target dir between builds; the binary is
# copied out of the cached target dir, which does not persist into the image.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p ratebench \
    && install -D -m 0755 target/release/ratebench /out/ratebench

# ---- run ----
FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin ratebench
COPY --from=builder /out/ratebench /usr/local/bin/ratebench
USER ratebench
EXPOSE 9187
ENTRYPOINT ["/usr/local/bin/ratebench"]
CMD ["run", "--virtual", "--listen", "0.0.0.0:9187", "--token-file", "/run/secrets/ratebench_token"]
