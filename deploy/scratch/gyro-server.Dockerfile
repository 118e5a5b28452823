# gyro-server without a registry: deploy/build-images.sh assembles the build context (rootfs/:
# the release binary, exactly the shared libraries `ldd` lists, the dynamic loader,
# /etc/passwd and /etc/group with the user gyro, uid 10001, and /tmp) and builds this file.
# Nothing is pulled. With a registry, deploy/Dockerfile builds the same image from base images.
FROM scratch
COPY rootfs/ /
# The run store. A named volume mounted here starts out owned by gyro (docker copies the
# image's ownership into a new volume).
COPY --chown=10001:10001 data/ /data/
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
# The default command is the learner, so the default check is its HTTP /healthz. A sim
# container replaces it (docker run --health-cmd, or a compose healthcheck) with
# `gyro-server health --grpc http://127.0.0.1:50051`.
HEALTHCHECK --interval=5s --timeout=4s --start-period=10s --retries=3 \
    CMD ["/usr/local/bin/gyro-server", "health", "--http", "http://127.0.0.1:8080", "--timeout", "3"]
ENTRYPOINT ["/usr/local/bin/gyro-server"]
CMD ["learner"]
