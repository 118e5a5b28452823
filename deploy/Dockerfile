# gyro-server and gyroctl images from base images, for machines with a registry:
#
#   docker build -f deploy/Dockerfile --target gyro-server -t gyro-server:local .
#   docker build -f deploy/Dockerfile --target gyroctl -t gyroctl:local .
#
# They are the same images as deploy/build-images.sh's registry-free `FROM scratch` ones (same
# user gyro uid 10001, /data volume, environment, ports, health check and entry point), on
# debian:bookworm-slim instead of scratch (RUNTIME_IMAGE: any Debian-based image with
# useradd; the binaries need only glibc and libgcc). The build stage is the Rust toolchain the
# project is built with (RUST_IMAGE). Not built by CI here: this machine has no registry.
ARG RUST_IMAGE=rust:1.95-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim

FROM ${RUST_IMAGE} AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p gyro-server -p gyroctl \
    && mkdir -p /out \
    && for b in gyro-server gyroctl; do \
        install -m 0755 "target/release/$b" "/out/$b" && strip --strip-debug "/out/$b"; \
    done

FROM ${RUNTIME_IMAGE} AS runtime
RUN groupadd --gid 10001 gyro \
    && useradd --uid 10001 --gid gyro --home-dir /data --no-create-home --shell /usr/sbin/nologin gyro \
    && mkdir -p /data && chown gyro:gyro /data

FROM runtime AS gyroctl
COPY --from=build /out/gyroctl /usr/local/bin/gyroctl
USER 10001:10001
ENV GYRO_LEARNER=http://learner:50052
ENTRYPOINT ["/usr/local/bin/gyroctl"]
CMD ["--help"]

FROM runtime AS gyro-server
COPY --from=build /out/gyro-server /usr/local/bin/gyro-server
USER 10001:10001
WORKDIR /data
VOLUME ["/data"]
ENV GYRO_DATA=/data \
    GYRO_LEARNER_LISTEN=0.0.0.0:50052 \
    GYRO_HTTP=0.0.0.0:8080 \
    GYRO_SIM_LISTEN=0.0.0.0:50051 \
    RUST_LOG=info \
    NO_COLOR=1
EXPOSE 50051 50052 8080
HEALTHCHECK --interval=5s --timeout=4s --start-period=10s --retries=3 \
    CMD ["/usr/local/bin/gyro-server", "health", "--http", "http://127.0.0.1:8080", "--timeout", "3"]
ENTRYPOINT ["/usr/local/bin/gyro-server"]
CMD ["learner"]
