# A local cluster: one learner, the Docker host's relay and N actors.
#
#   deploy/build-images.sh                                              # the two FROM-scratch images
#   docker compose -f deploy/docker-compose.yml up -d --scale actor=3   # or docker-compose, the same arguments
#   curl -s http://127.0.0.1:9100/metrics | grep vsn_learner_           # progress
#   curl -s http://127.0.0.1:9102/metrics | grep vsn_relay_             # the relay's sums
#   docker compose -f deploy/docker-compose.yml down                    # stop (add -v to drop the run dir)
#
# The run dir (config, checkpoints, metrics.jsonl) lives in the named volume `run-dir`, so a restarted learner
# resumes from its newest checkpoint. Ports are published on 127.0.0.1 only; VSN_METRICS_PORT and VSN_GRPC_PORT
# move them. Actors on other hosts can join through the published gRPC port (see README, "Run a cluster").
#
# The actors push to the host's relay (`learner relay`), which sends the learner one sum of their gradients per
# batch and hands them the weights of its reply; while it is away they push to the learner itself (their second
# address). Actors on other hosts use a relay of their own host (README, "Relays").
#
# Two secrets, each made at first start (random) by a one-shot service and kept after: the actors' token in the
# volume `secrets` (service `token`), which the actors present to the relay and the learner, and the relay token
# in `relay-secrets` (service `relay-token`), which the relay presents to the learner and which only the two of
# them mount: it lets a client push sums that count as many gradients, so an actor must never hold it. Set
# VSN_TOKEN and VSN_RELAY_TOKEN (for example in an env file next to this one, `.env`) to bring your own. Copy them
# out for other hosts: the actors' token for their actors, both for their relays (`learner relay --token-file
# token --relay-token-file relay-token`):
#   docker cp "$(docker compose -f deploy/docker-compose.yml ps -q learner)":/secrets/token ./token
#   docker cp "$(docker compose -f deploy/docker-compose.yml ps -q learner)":/relay-secrets/relay-token ./relay-token
services:
  token:
    image: vsn-learner:latest
    command: ["token", "--out", "/secrets/token", "--from-env", "VSN_TOKEN"]
    environment:
      VSN_TOKEN: "${VSN_TOKEN:-}"
    volumes:
      - secrets:/secrets
    restart: "no"
  relay-token:
    image: vsn-learner:latest
    command: ["token", "--out", "/relay-secrets/relay-token", "--from-env", "VSN_RELAY_TOKEN"]
    environment:
      VSN_RELAY_TOKEN: "${VSN_RELAY_TOKEN:-}"
    volumes:
      - relay-secrets:/relay-secrets
    restart: "no"
  learner:
    image: vsn-learner:latest
    command:
      - serve
      - --listen
      - 0.0.0.0:50051
      - --metrics
      - 0.0.0.0:9100
      - --run-dir
      - /run-dir
      - --checkpoint-every
      - "${VSN_CHECKPOINT_EVERY:-100}"
      - --token-file
      - /secrets/token
      - --relay-token-file
      - /relay-secrets/relay-token
    volumes:
      - run-dir:/run-dir
      - secrets:/secrets:ro
      - relay-secrets:/relay-secrets:ro
    depends_on:
      token:
        condition: service_completed_successfully
      relay-token:
        condition: service_completed_successfully
    ports:
      - "127.0.0.1:${VSN_METRICS_PORT:-9100}:9100"
      - "127.0.0.1:${VSN_GRPC_PORT:-50051}:50051"
    healthcheck:
      # The image has no shell: the learner binary asks its own gRPC health service.
      test: ["CMD", "/learner", "health", "--address", "http://127.0.0.1:50051"]
      interval: 5s
      timeout: 4s
      retries: 3
      start_period: 10s
    stop_signal: SIGTERM
    stop_grace_period: 30s
    restart: unless-stopped
  relay:
    image: vsn-learner:latest
    command:
      - relay
      - --learner
      - http://learner:50051
      - --listen
      - 0.0.0.0:50052
      - --metrics
      - 0.0.0.0:9102
      - --token-file
      - /secrets/token
      - --relay-token-file
      - /relay-secrets/relay-token
    volumes:
      - secrets:/secrets:ro
      - relay-secrets:/relay-secrets:ro
    depends_on:
      learner:
        condition: service_healthy
    ports:
      - "127.0.0.1:${VSN_RELAY_METRICS_PORT:-9102}:9102"
    healthcheck:
      test: ["CMD", "/learner", "health", "--address", "http://127.0.0.1:50052"]
      interval: 5s
      timeout: 4s
      retries: 3
      start_period: 10s
    stop_signal: SIGTERM
    stop_grace_period: 15s
    restart: unless-stopped
  actor:
    image: vsn-actor:latest
    command:
      - --learner
      - http://relay:50052,http://learner:50051
      - --metrics
      - 0.0.0.0:9101
      - --token-file
      - /secrets/token
    # The actors' token only: never `relay-secrets`.
    volumes:
      - secrets:/secrets:ro
    depends_on:
      relay:
        condition: service_healthy
    stop_signal: SIGTERM
    restart: unless-stopped
volumes:
  run-dir:
  secrets:
  relay-secrets:
