# Prometheus without a registry: deploy/build-images.sh extracts Debian's prometheus package
# (apt-get download, dpkg-deb -x: nothing is installed on the host) and assembles rootfs/ with
# its binary, the libraries `ldd` lists (none for a static build) and deploy/prometheus/prometheus.yml.
FROM scratch
COPY rootfs/ /
COPY --chown=10001:10001 data/ /prometheus/
USER 10001:10001
WORKDIR /prometheus
VOLUME ["/prometheus"]
EXPOSE 9090
ENTRYPOINT ["/bin/prometheus"]
CMD ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus", "--storage.tsdb.retention.time=7d", "--web.listen-address=:9090"]
