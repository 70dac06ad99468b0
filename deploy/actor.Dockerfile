# An actor: one statically linked binary and nothing else (built by deploy/build-images.sh).
FROM scratch
COPY actor /actor
# Prometheus metrics.
EXPOSE 9101
ENTRYPOINT ["/actor"]
CMD ["--learner", "http://learner:50051", "--metrics", "0.0.0.0:9101"]
