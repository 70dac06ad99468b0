#!/usr/bin/env bash
# The compose cluster test: build the images, bring up a learner, a relay and 3 actors that push through it,
# watch progress through the learner's and the relay's metrics endpoints (every gradient goes through the relay's
# sums), check the two tokens (the actors' and the relay's, which no actor mounts), kill one actor container and
# bring a replacement, restart the learner container and check that it resumes from its checkpoint and that
# training goes on through the relay; then tear it all down.
#
#   deploy/compose-test.sh            # SKIP_BUILD=1 to reuse images built by deploy/build-images.sh
#
# Exit status 0 only when every check passed. Needs a Docker engine and docker compose (or docker-compose).
set -euo pipefail
cd "$(dirname "$0")/.."

if docker compose version >/dev/null 2>&1; then compose=(docker compose); else compose=(docker-compose); fi
project="vsn-compose-test-$$"
export VSN_METRICS_PORT="${VSN_METRICS_PORT:-19100}" VSN_GRPC_PORT="${VSN_GRPC_PORT:-15051}" VSN_CHECKPOINT_EVERY=20
export VSN_RELAY_METRICS_PORT="${VSN_RELAY_METRICS_PORT:-19102}"
cluster() { "${compose[@]}" -f deploy/docker-compose.yml -p "$project" "$@"; }
log() { echo "compose-test: $*"; }
fail() { echo "compose-test: FAILED: $*" >&2; exit 1; }

cleanup() {
    mkdir -p target
    cluster logs --no-color >target/compose-test.log 2>&1 || true
    cluster down -v --remove-orphans >/dev/null 2>&1 || true
}
trap cleanup EXIT

# The value of one metric of the learner (of the relay with PORT=$VSN_RELAY_METRICS_PORT), or nothing while the
# endpoint does not answer.
metric() {
    curl -fsS --max-time 2 "http://127.0.0.1:${PORT:-$VSN_METRICS_PORT}/metrics" 2>/dev/null | awk -v m="$1" '$1 == m {print $2}'
}

# Waits until metric $1 is at least $2, for at most $3 seconds; prints the value.
wait_metric() {
    local value=""
    for ((i = 0; i < $3; i++)); do
        value="$(metric "$1")"
        if [ -n "$value" ] && awk -v v="$value" -v m="$2" 'BEGIN { exit !(v >= m) }'; then
            echo "$value"
            return 0
        fi
        sleep 1
    done
    fail "$1 did not reach $2 in $3 s (last: ${value:-no answer}); logs in target/compose-test.log"
}

[ "${SKIP_BUILD:-0}" = 1 ] || deploy/build-images.sh

log "starting a learner, a relay and 3 actors (project $project)"
cluster up -d --scale actor=3
updates="$(wait_metric vsn_learner_updates_applied_total 30 240)"
connected="$(wait_metric vsn_learner_actors_connected 3 60)"
log "training: $updates updates, $connected actors connected"
# Through the relay: the learner's gradients are the relay's, and the relay sent fewer pushes than it took.
# (The learner first: a gradient it counts went through the relay before.)
PORT=$VSN_RELAY_METRICS_PORT wait_metric vsn_relay_sums_sent_total 10 60 >/dev/null
received="$(metric vsn_learner_pushes_received_total)"
sums="$(PORT=$VSN_RELAY_METRICS_PORT metric vsn_relay_sums_sent_total)"
relayed="$(PORT=$VSN_RELAY_METRICS_PORT metric vsn_relay_gradients_received_total)"
awk -v r="$relayed" -v s="$sums" 'BEGIN { exit !(s <= r && r > 0) }' || fail "the relay sent $sums sums of $relayed gradients"
awk -v l="$received" -v r="$relayed" 'BEGIN { exit !(l <= r) }' ||
    fail "the learner received $received gradients, more than the $relayed the relay took: some went around it"
log "through the relay: $relayed gradients in $sums sums; the learner counted $received"

# The token the one-shot service made at first start: the actors train with it, and one without it is refused.
docker cp "$(cluster ps -q learner)":/secrets/token target/compose-token >/dev/null 2>&1 || fail "no token in the secrets volume"
grep -Eq '^[0-9a-f]{64}$' target/compose-token || fail "the generated token is not 64 hex digits"
if cluster run --rm --no-deps actor --learner http://learner:50051 --max-pushes 1 >/dev/null 2>&1; then
    fail "an actor without the token was let in"
fi
if cluster run --rm --no-deps actor --learner http://relay:50052 --max-pushes 1 >/dev/null 2>&1; then
    fail "an actor without the token was let in by the relay"
fi
log "token made at first start; an actor without it is refused, at the learner and at the relay"

# The relay token, made by its own one-shot service: apart from the actors' (the relay's sums above went through
# with it) and mounted in no actor container.
docker cp "$(cluster ps -q learner)":/relay-secrets/relay-token target/compose-relay-token >/dev/null 2>&1 ||
    fail "no relay token in the relay-secrets volume"
grep -Eq '^[0-9a-f]{64}$' target/compose-relay-token || fail "the generated relay token is not 64 hex digits"
if cmp -s target/compose-token target/compose-relay-token; then fail "the relay token is the actors' token"; fi
actors="$(cluster ps -q actor)"
[ -n "$actors" ] || fail "no actor container"
# (One line a container, VOLUME:DESTINATION for each mount; the ids unquoted, one word each.)
# shellcheck disable=SC2086
mounts="$(docker inspect --format '{{range .Mounts}}{{.Name}}:{{.Destination}} {{end}}' $actors)"
# (Every line names the actors' token: the format read the mounts.)
if grep -vq ':/secrets ' <<<"$mounts"; then fail "an actor container without the actors' token mounted: $mounts"; fi
if grep -q 'relay-secrets' <<<"$mounts"; then fail "an actor container mounts the relay token: $mounts"; fi
log "relay token made at first start, apart from the actors' token, mounted in no actor"

# No `| head`: closing the pipe early would fail the pipeline under pipefail (SIGPIPE, seen).
victim="$(cluster ps -q actor)"
victim="${victim%%$'\n'*}"
[ -n "$victim" ] || fail "no actor container"
docker kill "$victim" >/dev/null
log "killed actor container ${victim:0:12}"
updates="$(wait_metric vsn_learner_updates_applied_total $((${updates%.*} + 30)) 120)"
log "training went on: $updates updates"
cluster up -d --scale actor=3 --no-recreate >/dev/null 2>&1
connected="$(wait_metric vsn_learner_actors_connected 3 120)"
log "replacement joined: $connected actors connected"

version="$(metric vsn_learner_weight_version)"
log "restarting the learner container at version $version"
cluster restart learner >/dev/null 2>&1
# (The logs go through a variable: `grep -q` closing a pipe early would fail the pipeline under pipefail.)
learner_log() { cluster logs --no-color learner 2>&1; }
# (A stop at a version the interval has just checkpointed says so instead of writing it again.)
if ! grep -q "final checkpoint written" <<<"$(learner_log)"; then
    learner_log | tail -n 30 >&2
    fail "no final checkpoint at the learner's stop"
fi
resumed="$(wait_metric vsn_learner_updates_applied_total 10 180)"
grep -q "resumed from checkpoint" <<<"$(learner_log)" || fail "the restarted learner did not resume"
now="$(metric vsn_learner_weight_version)"
awk -v now="$now" -v before="$version" 'BEGIN { exit !(now >= before) }' ||
    fail "version went back from $version to $now after the restart"
connected="$(wait_metric vsn_learner_actors_connected 3 120)"
log "resumed: version $version -> $now, $resumed updates since the restart, $connected actors reconnected"
# The relay followed the restarted learner: its sums go on.
sums_now="$(PORT=$VSN_RELAY_METRICS_PORT wait_metric vsn_relay_sums_sent_total $((${sums%.*} + 10)) 120)"
grep -q "follows its new lineage" <<<"$(cluster logs --no-color relay 2>&1)" || fail "the relay did not follow the restarted learner"
log "the relay registered with the restarted learner: $sums_now sums sent"
log "PASSED"
