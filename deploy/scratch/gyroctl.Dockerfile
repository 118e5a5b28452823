# gyroctl without a registry (see gyro-server.Dockerfile): the client binary and its libraries.
FROM scratch
COPY rootfs/ /
USER 10001:10001
ENV GYRO_LEARNER=http://learner:50052
ENTRYPOINT ["/usr/local/bin/gyroctl"]
CMD ["--help"]
