# `promtool test rules deploy/prometheus/alerts_test.yml` (run by .ci/run): each alert of alerts.yml fires when it
# should and stays quiet in the healthy and idle cases. Series are one sample a minute; `a+bxN` is a counter that
# starts at a and grows by b each minute for N minutes (so 0+1000x40 is 1,000 pushes a minute).
# promtool compares an alert's annotations exactly, so a change to a summary or description in alerts.yml must be
# made here too: each text is written out once (the &anchors) and reused (the *aliases).
rule_files: [alerts.yml]
evaluation_interval: 1m

tests:
  # Healthy: 1,000 pushes a minute, 1% dropped (6 stale + 4 out of step), updates applied, serving, scraped.
  # Nothing fires, at any time.
  - name: healthy learner, 1% of the gradients dropped
    interval: 1m
    input_series:
      - series: 'vsn_learner_pushes_received_total{job="vsn-learner",instance="learner-0:9100"}'
        values: '0+1000x40'
      - series: 'vsn_learner_gradients_dropped_total{job="vsn-learner",instance="learner-0:9100",reason="stale"}'
        values: '0+6x40'
      - series: 'vsn_learner_gradients_dropped_total{job="vsn-learner",instance="learner-0:9100",reason="out_of_step"}'
        values: '0+4x40'
      - series: 'vsn_learner_updates_applied_total{job="vsn-learner",instance="learner-0:9100"}'
        values: '0+500x40'
      - series: 'vsn_learner_serving{job="vsn-learner",instance="learner-0:9100"}'
        values: '1x40'
      - series: 'up{job="vsn-learner",instance="learner-0:9100"}'
        values: '1x40'
    alert_rule_test:
      - {eval_time: 5m, alertname: VsnGradientsWasted, exp_alerts: []}
      - {eval_time: 30m, alertname: VsnGradientsWasted, exp_alerts: []}
      - {eval_time: 5m, alertname: VsnNoUpdatesWhilePushesArrive, exp_alerts: []}
      - {eval_time: 30m, alertname: VsnNoUpdatesWhilePushesArrive, exp_alerts: []}
      - {eval_time: 5m, alertname: VsnLearnerNotServing, exp_alerts: []}
      - {eval_time: 30m, alertname: VsnLearnerNotServing, exp_alerts: []}

  # 10% dropped (60 stale + 40 out of step a minute, summed over the reasons): pending at first, firing once it has
  # lasted 10 minutes. Updates still go on, so only this alert fires.
  - name: 10% of the gradients dropped
    interval: 1m
    input_series:
      - series: 'vsn_learner_pushes_received_total{job="vsn-learner",instance="learner-0:9100"}'
        values: '0+1000x40'
      - series: 'vsn_learner_gradients_dropped_total{job="vsn-learner",instance="learner-0:9100",reason="stale"}'
        values: '0+60x40'
      - series: 'vsn_learner_gradients_dropped_total{job="vsn-learner",instance="learner-0:9100",reason="out_of_step"}'
        values: '0+40x40'
      - series: 'vsn_learner_updates_applied_total{job="vsn-learner",instance="learner-0:9100"}'
        values: '0+450x40'
      - series: 'vsn_learner_serving{job="vsn-learner",instance="learner-0:9100"}'
        values: '1x40'
      - series: 'up{job="vsn-learner",instance="learner-0:9100"}'
        values: '1x40'
    alert_rule_test:
      - {eval_time: 5m, alertname: VsnGradientsWasted, exp_alerts: []}
      - eval_time: 25m
        alertname: VsnGradientsWasted
        exp_alerts:
          - exp_labels: {severity: warning}
            exp_annotations:
              summary: "The learner drops 10% of the gradients it receives (over 3%)"
              description: >-
                Over the last 10 minutes 10% of the pushes that reached the learner were dropped instead of trained
                on: the actors' work is being thrown away. See which reason dominates with `sum by (reason)
                (rate(vsn_learner_gradients_dropped_total[10m]))`. stale: pushes arrive more than --max-staleness
                versions late, from actors much slower than the rest or far from the learner; find them
                (vsn_actor_rollout_seconds on the actors, their nodes' load), move them nearer, or raise
                --max-staleness. out_of_step: in reproducible mode an actor pushed from other weights than its turn
                implies (usually an actor that restarted); the run is no longer reproducible, check the actor pods'
                restarts. after_end: the run has used its gradient budget and actors still push; scale the actors to
                0. over_share: an update takes one push from each actor, and one actor pushes so much faster than
                the others that its waiting places are full; look for an actor on a faster or idle node, or two
                actors running with the same --id.
      - {eval_time: 25m, alertname: VsnNoUpdatesWhilePushesArrive, exp_alerts: []}
      - {eval_time: 25m, alertname: VsnLearnerNotServing, exp_alerts: []}

  # Idle: the counters stand still (no actor pushes). 0 dropped of 0 received is no waste, and no pushes arrive, so
  # neither rate alert fires.
  - name: idle learner, nothing received
    interval: 1m
    input_series:
      - series: 'vsn_learner_pushes_received_total{job="vsn-learner",instance="learner-0:9100"}'
        values: '5000x40'
      - series: 'vsn_learner_gradients_dropped_total{job="vsn-learner",instance="learner-0:9100",reason="stale"}'
        values: '800x40'
      - series: 'vsn_learner_updates_applied_total{job="vsn-learner",instance="learner-0:9100"}'
        values: '4000x40'
      - series: 'vsn_learner_serving{job="vsn-learner",instance="learner-0:9100"}'
        values: '1x40'
      - series: 'up{job="vsn-learner",instance="learner-0:9100"}'
        values: '1x40'
    alert_rule_test:
      - {eval_time: 30m, alertname: VsnGradientsWasted, exp_alerts: []}
      - {eval_time: 30m, alertname: VsnNoUpdatesWhilePushesArrive, exp_alerts: []}
      - {eval_time: 30m, alertname: VsnLearnerNotServing, exp_alerts: []}

  # The guard: drops counted while the received counter stands still would be an infinite share (x / 0); the
  # `> 0` clause on what was received keeps it quiet.
  - name: drops but nothing received, no division by zero
    interval: 1m
    input_series:
      - series: 'vsn_learner_pushes_received_total{job="vsn-learner",instance="learner-0:9100"}'
        values: '5000x40'
      - series: 'vsn_learner_gradients_dropped_total{job="vsn-learner",instance="learner-0:9100",reason="after_end"}'
        values: '0+10x40'
    alert_rule_test:
      - {eval_time: 30m, alertname: VsnGradientsWasted, exp_alerts: []}

  # Stalled: 1,000 pushes a minute keep arriving, but updates stop after 10 minutes. The 2-minute rate reaches 0 at
  # 12m; the alert is pending then and fires at 14m.
  - name: updates stop while pushes arrive
    interval: 1m
    input_series:
      - series: 'vsn_learner_pushes_received_total{job="vsn-learner",instance="learner-0:9100"}'
        values: '0+1000x30'
      - series: 'vsn_learner_updates_applied_total{job="vsn-learner",instance="learner-0:9100"}'
        values: '0+500x10 5000x20'
    alert_rule_test:
      - {eval_time: 10m, alertname: VsnNoUpdatesWhilePushesArrive, exp_alerts: []}
      - {eval_time: 13m, alertname: VsnNoUpdatesWhilePushesArrive, exp_alerts: []}
      - eval_time: 14m
        alertname: VsnNoUpdatesWhilePushesArrive
        exp_alerts:
          - exp_labels: {severity: critical}
            exp_annotations:
              summary: &no_updates_summary "The learner receives pushes but has applied no update for 2 minutes"
              description: &no_updates_1000 >-
                Actors push (the apply thread takes 16.67 pushes/s, or that many wait for it) but
                vsn_learner_updates_applied_total has not moved for at least 2 minutes, so training has stopped. If
                vsn_learner_pushes_waiting stays above 0 while vsn_learner_pushes_received_total stands still, the
                apply thread is stuck (a hung disk under a reproducible run or the final checkpoint, or a bug): its
                health turns NOT_SERVING after --apply-stall-limit. Look at the learner's log (`kubectl logs
                statefulset/learner`) for an error from the apply thread or a failing checkpoint
                (vsn_learner_checkpoint_failures_total), and at `sum by (reason)
                (rate(vsn_learner_gradients_dropped_total[2m]))`: if every push is dropped as stale the actors are
                too far behind, as after_end the run has finished and the actors should be stopped. In reproducible
                mode nothing is applied until every actor slot has pushed once: check that all the actors are
                running.

  # A stuck apply thread: from 10m it takes no push (pushes_received_total stands still, as it is the thread's own
  # count) and applies nothing, while 8 pushes wait in its queue. The received rate is 0, so only the waiting gauge
  # can see it: pending once the 2-minute windows hold only the stuck samples, firing 2 minutes later.
  - name: the apply thread is stuck with pushes waiting
    interval: 1m
    input_series:
      - series: 'vsn_learner_pushes_received_total{job="vsn-learner",instance="learner-0:9100"}'
        values: '0+500x10 5000x20'
      - series: 'vsn_learner_updates_applied_total{job="vsn-learner",instance="learner-0:9100"}'
        values: '0+250x10 2500x20'
      - series: 'vsn_learner_pushes_waiting{job="vsn-learner",instance="learner-0:9100"}'
        values: '0x10 8x20'
    alert_rule_test:
      - {eval_time: 10m, alertname: VsnNoUpdatesWhilePushesArrive, exp_alerts: []}
      - {eval_time: 12m, alertname: VsnNoUpdatesWhilePushesArrive, exp_alerts: []}
      - eval_time: 16m
        alertname: VsnNoUpdatesWhilePushesArrive
        exp_alerts:
          - exp_labels: {severity: critical}
            exp_annotations:
              summary: *no_updates_summary
              description: >-
                Actors push (the apply thread takes 8 pushes/s, or that many wait for it) but
                vsn_learner_updates_applied_total has not moved for at least 2 minutes, so training has stopped. If
                vsn_learner_pushes_waiting stays above 0 while vsn_learner_pushes_received_total stands still, the
                apply thread is stuck (a hung disk under a reproducible run or the final checkpoint, or a bug): its
                health turns NOT_SERVING after --apply-stall-limit. Look at the learner's log (`kubectl logs
                statefulset/learner`) for an error from the apply thread or a failing checkpoint
                (vsn_learner_checkpoint_failures_total), and at `sum by (reason)
                (rate(vsn_learner_gradients_dropped_total[2m]))`: if every push is dropped as stale the actors are
                too far behind, as after_end the run has finished and the actors should be stopped. In reproducible
                mode nothing is applied until every actor slot has pushed once: check that all the actors are
                running.

  # An idle learner after its actors stopped: nothing waits, nothing is received or applied; quiet.
  - name: idle learner, nothing waiting
    interval: 1m
    input_series:
      - series: 'vsn_learner_pushes_received_total{job="vsn-learner",instance="learner-0:9100"}'
        values: '5000x30'
      - series: 'vsn_learner_updates_applied_total{job="vsn-learner",instance="learner-0:9100"}'
        values: '2500x30'
      - series: 'vsn_learner_pushes_waiting{job="vsn-learner",instance="learner-0:9100"}'
        values: '0x30'
    alert_rule_test:
      - {eval_time: 25m, alertname: VsnNoUpdatesWhilePushesArrive, exp_alerts: []}

  # A learner that has not applied its first update exports no updates counter at all; pushes arriving for 2
  # minutes with none applied still fire.
  - name: pushes arrive, no update ever applied (no updates series yet)
    interval: 1m
    input_series:
      - series: 'vsn_learner_pushes_received_total{job="vsn-learner",instance="learner-0:9100"}'
        values: '0+1000x10'
    alert_rule_test:
      - eval_time: 5m
        alertname: VsnNoUpdatesWhilePushesArrive
        exp_alerts:
          - exp_labels: {severity: critical}
            exp_annotations:
              summary: *no_updates_summary
              description: *no_updates_1000

  # NOT_SERVING from 6m on while the metrics endpoint still answers: pending at 6m, firing from 7m.
  - name: health NOT_SERVING
    interval: 1m
    input_series:
      - series: 'vsn_learner_serving{job="vsn-learner",instance="learner-0:9100"}'
        values: '1x5 0x10'
      - series: 'up{job="vsn-learner",instance="learner-0:9100"}'
        values: '1x15'
    alert_rule_test:
      - {eval_time: 5m, alertname: VsnLearnerNotServing, exp_alerts: []}
      - {eval_time: 6m, alertname: VsnLearnerNotServing, exp_alerts: []}
      - eval_time: 8m
        alertname: VsnLearnerNotServing
        exp_alerts:
          - exp_labels: {severity: critical, job: vsn-learner, instance: "learner-0:9100"}
            exp_annotations:
              summary: "The learner learner-0:9100 is not serving or cannot be scraped"
              description: &not_serving >-
                For at least 1 minute the learner has either reported NOT_SERVING (vsn_learner_serving is 0), or its
                metrics endpoint on port 9100 has not answered (up is 0), or Prometheus has no target of job
                vsn-learner at all. Actors cannot train until it is back. Check the pod: `kubectl get pod
                learner-0`, `kubectl describe pod learner-0` (probe failures, a Pending pod waiting for its run-dir
                volume, the Secret vsn-token missing) and `kubectl logs learner-0 --previous` for why the last one
                exited. If the pod runs and answers but no target exists, the Prometheus scrape job is not named
                vsn-learner (see the top of deploy/prometheus/alerts.yml).

  # A restart: NOT_SERVING for two 15 s scrapes, then serving again. Shorter than `for: 1m`, so it never fires.
  - name: short restart, NOT_SERVING for 30 s
    interval: 15s
    input_series:
      - series: 'vsn_learner_serving{job="vsn-learner",instance="learner-0:9100"}'
        values: '1x19 0 0 1x20'
      - series: 'up{job="vsn-learner",instance="learner-0:9100"}'
        values: '1x41'
    alert_rule_test:
      - {eval_time: 5m, alertname: VsnLearnerNotServing, exp_alerts: []}
      - {eval_time: 6m, alertname: VsnLearnerNotServing, exp_alerts: []}
      - {eval_time: 10m, alertname: VsnLearnerNotServing, exp_alerts: []}

  # The metrics endpoint stops answering at 6m (up is 0; the learner's own series go stale): firing from 7m.
  - name: scrape target down
    interval: 1m
    input_series:
      - series: 'vsn_learner_serving{job="vsn-learner",instance="learner-0:9100"}'
        values: '1x5 stale'
      - series: 'up{job="vsn-learner",instance="learner-0:9100"}'
        values: '1x5 0x10'
    alert_rule_test:
      - {eval_time: 5m, alertname: VsnLearnerNotServing, exp_alerts: []}
      - eval_time: 8m
        alertname: VsnLearnerNotServing
        exp_alerts:
          - exp_labels: {severity: critical, job: vsn-learner, instance: "learner-0:9100"}
            exp_annotations:
              summary: "The learner learner-0:9100 is not serving or cannot be scraped"
              description: *not_serving

  # No target of job vsn-learner at all (the pod is gone, or the scrape job has another name): fires, with no
  # instance to name.
  - name: no learner target
    interval: 1m
    input_series:
      - series: 'up{job="kubernetes-pods",instance="actor-0:9101"}'
        values: '1x10'
    alert_rule_test:
      - eval_time: 5m
        alertname: VsnLearnerNotServing
        exp_alerts:
          - exp_labels: {severity: critical, job: vsn-learner}
            exp_annotations:
              summary: "The learner is not serving or cannot be scraped"
              description: *not_serving
