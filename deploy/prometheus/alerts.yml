# Prometheus alerting rules for the learner. Load it with `rule_files: [alerts.yml]` in prometheus.yml; in
# Kubernetes, `kubectl apply -k deploy/k8s` makes it the ConfigMap `vsn-learner-alerts` (key `alerts.yml`) to
# mount into the Prometheus pod. `alerts_test.yml` beside it holds the cases `promtool test rules` checks in CI.
#
# The rules expect the learner's scrape job to be named `vsn-learner` (VsnLearnerNotServing reads
# `up{job="vsn-learner"}`, and fires when no such target exists at all, so a job of another name shows at once).
# The learner pod carries the usual `prometheus.io/scrape` and `prometheus.io/port: "9100"` annotations; a job
# that keeps only the learner's pods, by their label, is:
#
#   - job_name: vsn-learner
#     kubernetes_sd_configs: [{role: pod}]
#     relabel_configs:
#       - {source_labels: [__meta_kubernetes_pod_label_app], regex: vsn-learner, action: keep}
#       - {source_labels: [__meta_kubernetes_pod_container_port_name], regex: metrics, action: keep}
#
# The 2-minute windows need at least two scrapes in them: scrape every 30 s or more often.
groups:
  - name: vsn-learner
    rules:
      # Gradients that reached the learner's apply thread but went into no update, as a share of all that did.
      # The second clause keeps it quiet when nothing arrives (no division by zero).
      - alert: VsnGradientsWasted
        expr: |
          (
              sum(rate(vsn_learner_gradients_dropped_total[10m]))
            /
              sum(rate(vsn_learner_pushes_received_total[10m]))
          ) > 0.03
          and on()
          sum(rate(vsn_learner_pushes_received_total[10m])) > 0
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "The learner drops {{ $value | humanizePercentage }} of the gradients it receives (over 3%)"
          description: >-
            Over the last 10 minutes {{ $value | humanizePercentage }} of the pushes that reached the learner were
            dropped instead of trained on: the actors' work is being thrown away. See which reason dominates with
            `sum by (reason) (rate(vsn_learner_gradients_dropped_total[10m]))`.
            stale: pushes arrive more than --max-staleness versions late, from actors much slower than the rest or
            far from the learner; find them (vsn_actor_rollout_seconds on the actors, their nodes' load), move them
            nearer, or raise --max-staleness.
            out_of_step: in reproducible mode an actor pushed from other weights than its turn implies (usually an
            actor that restarted); the run is no longer reproducible, check the actor pods' restarts.
            after_end: the run has used its gradient budget and actors still push; scale the actors to 0.
            over_share: an update takes one push from each actor, and one actor pushes so much faster than the
            others that its waiting places are full; look for an actor on a faster or idle node, or two actors
            running with the same --id.

      # Pushes come in, or wait for the apply thread, but the weights do not move: the apply thread is stuck or has
      # stopped, or every push is dropped. A stuck thread counts nothing itself (pushes_received_total is its count
      # and stands still with it), so the rule also reads vsn_learner_pushes_waiting, what the handlers handed over
      # and the thread has not taken, throughout the window. `or on() vector(0)` counts a learner that has not
      # applied its first update yet as 0 updates.
      - alert: VsnNoUpdatesWhilePushesArrive
        expr: |
          (
              sum(rate(vsn_learner_pushes_received_total[2m])) > 0
            or on()
              sum(min_over_time(vsn_learner_pushes_waiting[2m])) > 0
          )
          and on()
          (sum(rate(vsn_learner_updates_applied_total[2m])) or on() vector(0)) == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "The learner receives pushes but has applied no update for 2 minutes"
          description: >-
            Actors push (the apply thread takes {{ $value | humanize }} pushes/s, or that many wait for it) but
            vsn_learner_updates_applied_total has not moved for at least 2 minutes, so training has stopped. If
            vsn_learner_pushes_waiting stays above 0 while vsn_learner_pushes_received_total stands still, the apply
            thread is stuck (a hung disk under a reproducible run or the final checkpoint, or a bug): its health
            turns NOT_SERVING after --apply-stall-limit. Look at the learner's log (`kubectl logs
            statefulset/learner`) for an error from the apply thread or a failing checkpoint
            (vsn_learner_checkpoint_failures_total), and at `sum by (reason)
            (rate(vsn_learner_gradients_dropped_total[2m]))`: if every push is dropped as stale the actors are too
            far behind, as after_end the run has finished and the actors should be stopped. In reproducible mode
            nothing is applied until every actor slot has pushed once: check that all the actors are running.

      # The learner says it is not serving (its health is NOT_SERVING: shutting down, or the apply thread stopped),
      # its metrics endpoint does not answer, or Prometheus has no learner target at all.
      - alert: VsnLearnerNotServing
        expr: |
          vsn_learner_serving == 0
          or
          up{job="vsn-learner"} == 0
          or
          absent(up{job="vsn-learner"})
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "The learner{{ with $labels.instance }} {{ . }}{{ end }} is not serving or cannot be scraped"
          description: >-
            For at least 1 minute the learner has either reported NOT_SERVING (vsn_learner_serving is 0), or its
            metrics endpoint on port 9100 has not answered (up is 0), or Prometheus has no target of job
            vsn-learner at all. Actors cannot train until it is back. Check the pod: `kubectl get pod learner-0`,
            `kubectl describe pod learner-0` (probe failures, a Pending pod waiting for its run-dir volume, the
            Secret vsn-token missing) and `kubectl logs learner-0 --previous` for why the last one exited. If the
            pod runs and answers but no target exists, the Prometheus scrape job is not named vsn-learner (see the
            top of deploy/prometheus/alerts.yml).
