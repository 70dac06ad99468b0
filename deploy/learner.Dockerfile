# The learner: one statically linked binary and nothing else (built by deploy/build-images.sh).
FROM scratch
COPY learner /learner
# gRPC for actors, Prometheus metrics.
EXPOSE 50051 9100
VOLUME /run-dir
ENTRYPOINT ["/learner"]
CMD ["serve", "--listen", "0.0.0.0:50051", "--metrics", "0.0.0.0:9100", "--run-dir", "/run-dir"]
