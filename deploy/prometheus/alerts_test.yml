# Unit tests of alerts.yml:  promtool test rules deploy/prometheus/alerts_test.yml
# Each group feeds synthetic series and checks an alert fires when it should, with its labels and text, and
# stays quiet otherwise.
rule_files:
  - alerts.yml
evaluation_interval: 1m

tests:
  - name: a replica stops answering scrapes
    interval: 1m
    input_series:
      - series: 'up{job="atlasvla", instance="a:9464"}'
        values: "1 1 0 0 0 0 0"
      - series: 'up{job="atlasvla", instance="b:9464"}'
        values: "1x6"
    alert_rule_test:
      - alertname: AtlasVLATargetDown
        eval_time: 2m   # down for 0 m: pending
      - alertname: AtlasVLATargetDown
        eval_time: 4m
        exp_alerts:
          - exp_labels: {severity: page, job: atlasvla, instance: "a:9464"}
            exp_annotations:
              summary: "AtlasVLA replica a:9464 is not answering /metrics scrapes"
              description: >-
                Prometheus has failed to scrape a:9464 (job atlasvla) for 1 minute: the process is down,
                restarting or unreachable. Robots whose episodes lived there must start new episodes.
      - alertname: AtlasVLANoTargets
        eval_time: 6m

  - name: no target at all
    interval: 1m
    input_series:
      - series: 'up{job="node", instance="n:9100"}'
        values: "1x10"
    alert_rule_test:
      - alertname: AtlasVLANoTargets
        eval_time: 6m
        exp_alerts:
          - exp_labels: {severity: page}
            exp_annotations:
              summary: "No AtlasVLA replica is known to Prometheus"
              description: "No scrape target of an atlasvla job exists: service discovery or the scrape config is broken."

  - name: a replica up but NOT_SERVING beyond a drain
    interval: 1m
    input_series:
      - series: 'atlasvla_serving{job="atlasvla", instance="a:9464"}'
        values: "1 1 0 0 0 0 0"
      - series: 'atlasvla_serving{job="atlasvla", instance="b:9464"}'
        values: "1 0 1 1 1 1 1"   # one scrape while draining / loading: no alert
    alert_rule_test:
      - alertname: AtlasVLANotServing
        eval_time: 3m
      - alertname: AtlasVLANotServing
        eval_time: 5m
        exp_alerts:
          - exp_labels: {severity: page, job: atlasvla, instance: "a:9464"}
            exp_annotations:
              summary: "AtlasVLA replica a:9464 reports NOT_SERVING"
              description: >-
                a:9464 is up but its health has been NOT_SERVING for 2 minutes (the model did not load, or a
                drain that should last seconds is stuck). New episodes there are refused.

  - name: step latency p99 above the SLO on one replica
    interval: 1m
    # Replica a: 100 steps/min, 5 % of them between 0.3 and 0.5 s -> p99 0.46 s (interpolated).
    # Replica b: 100 steps/min, all under 0.05 s.
    input_series:
      - series: 'atlasvla_step_latency_seconds_bucket{job="atlasvla", instance="a:9464", le="0.05"}'
        values: "0+95x30"
      - series: 'atlasvla_step_latency_seconds_bucket{job="atlasvla", instance="a:9464", le="0.3"}'
        values: "0+95x30"
      - series: 'atlasvla_step_latency_seconds_bucket{job="atlasvla", instance="a:9464", le="0.5"}'
        values: "0+100x30"
      - series: 'atlasvla_step_latency_seconds_bucket{job="atlasvla", instance="a:9464", le="+Inf"}'
        values: "0+100x30"
      - series: 'atlasvla_step_latency_seconds_bucket{job="atlasvla", instance="b:9464", le="0.05"}'
        values: "0+100x30"
      - series: 'atlasvla_step_latency_seconds_bucket{job="atlasvla", instance="b:9464", le="0.3"}'
        values: "0+100x30"
      - series: 'atlasvla_step_latency_seconds_bucket{job="atlasvla", instance="b:9464", le="0.5"}'
        values: "0+100x30"
      - series: 'atlasvla_step_latency_seconds_bucket{job="atlasvla", instance="b:9464", le="+Inf"}'
        values: "0+100x30"
    alert_rule_test:
      - alertname: AtlasVLAStepLatencyP99High
        eval_time: 10m   # above the SLO since 1 m: pending for 10 m
      - alertname: AtlasVLAStepLatencyP99High
        eval_time: 20m
        exp_alerts:
          - exp_labels: {severity: page, job: atlasvla, instance: "a:9464"}
            exp_annotations:
              summary: "AtlasVLA step latency p99 460ms on a:9464 (SLO 250 ms)"
              description: >-
                The server-side step latency (request received to response ready) has had a 5-minute p99 above
                0.25 s for 10 minutes. Check the queue / model breakdown on the dashboard: a long queue means too
                many episodes for this replica (scale out, lower --max-episodes), a slow model means CPU
                contention.

  - name: server-side errors by code
    interval: 1m
    # Replica a: 100 steps/min and 5 INTERNAL/min (4.7 % of calls); 1 NOT_FOUND/min (a client error, quiet).
    # Replica b: 100 steps/min and 0.5 UNAVAILABLE/min (0.5 %: a drain, quiet).
    input_series:
      - series: 'atlasvla_steps_total{job="atlasvla", instance="a:9464"}'
        values: "0+100x20"
      - series: 'atlasvla_errors_total{job="atlasvla", instance="a:9464", code="INTERNAL"}'
        values: "0+5x20"
      - series: 'atlasvla_errors_total{job="atlasvla", instance="a:9464", code="NOT_FOUND"}'
        values: "0+1x20"
      - series: 'atlasvla_steps_total{job="atlasvla", instance="b:9464"}'
        values: "0+100x20"
      - series: 'atlasvla_errors_total{job="atlasvla", instance="b:9464", code="UNAVAILABLE"}'
        values: "0+0.5x20"
    alert_rule_test:
      - alertname: AtlasVLAServerErrors
        eval_time: 4m
      - alertname: AtlasVLAServerErrors
        eval_time: 10m
        exp_alerts:
          - exp_labels: {severity: page, job: atlasvla, instance: "a:9464", code: INTERNAL}
            exp_annotations:
              summary: "AtlasVLA INTERNAL errors on a:9464: 4.717% of calls"
              description: >-
                More than 1 % of calls to a:9464 have failed with INTERNAL for 5 minutes. UNAVAILABLE comes with
                drains (restarts); lasting this long, the replica is failing.
      - alertname: AtlasVLAClientErrors
        eval_time: 20m

  - name: client errors by code
    interval: 1m
    input_series:
      - series: 'atlasvla_steps_total{job="atlasvla", instance="a:9464"}'
        values: "0+90x30"
      - series: 'atlasvla_errors_total{job="atlasvla", instance="a:9464", code="UNAUTHENTICATED"}'
        values: "0+10x30"
    alert_rule_test:
      - alertname: AtlasVLAClientErrors
        eval_time: 10m
      - alertname: AtlasVLAClientErrors
        eval_time: 20m
        exp_alerts:
          - exp_labels: {severity: ticket, job: atlasvla, instance: "a:9464", code: UNAUTHENTICATED}
            exp_annotations:
              summary: "AtlasVLA UNAUTHENTICATED on a:9464: 10% of calls"
              description: >-
                More than 5 % of calls have been refused with UNAUTHENTICATED for 15 minutes: a robot sends bad
                requests, uses a wrong token, or keeps stepping episodes that expired or lived on another replica.
      - alertname: AtlasVLAServerErrors
        eval_time: 20m

  - name: episodes at and near --max-episodes
    interval: 1m
    input_series:
      - series: 'atlasvla_active_episodes{job="atlasvla", instance="a:9464"}'
        values: "50 60 62 64 64 64 64 64 64 64 64 64"
      - series: 'atlasvla_episode_limit{job="atlasvla", instance="a:9464"}'
        values: "64x11"
      - series: 'atlasvla_active_episodes{job="atlasvla", instance="b:9464"}'
        values: "10x11"
      - series: 'atlasvla_episode_limit{job="atlasvla", instance="b:9464"}'
        values: "64x11"
      - series: 'atlasvla_errors_total{job="atlasvla", instance="a:9464", code="RESOURCE_EXHAUSTED"}'
        values: "0 0 0 0+2x8"
    alert_rule_test:
      - alertname: AtlasVLAEpisodesNearLimit
        eval_time: 5m
      - alertname: AtlasVLAEpisodesNearLimit
        eval_time: 8m
        exp_alerts:
          - exp_labels: {severity: ticket, job: atlasvla, instance: "a:9464"}
            exp_annotations:
              summary: "AtlasVLA a:9464 holds 100% of its episode limit"
              description: >-
                Active episodes on a:9464 have stayed above 90 % of its episode limit (--max-episodes, or fewer when
                that many states would not fit in memory) for 5 minutes; new episodes will soon be refused with
                RESOURCE_EXHAUSTED.
      - alertname: AtlasVLAEpisodesRefused
        eval_time: 6m
      - alertname: AtlasVLAEpisodesRefused
        eval_time: 10m
        exp_alerts:
          - exp_labels: {severity: page, job: atlasvla, instance: "a:9464"}
            exp_annotations:
              summary: "AtlasVLA a:9464 refuses calls with RESOURCE_EXHAUSTED"
              description: >-
                a:9464 has answered RESOURCE_EXHAUSTED for 5 minutes: it holds --max-episodes episodes and refuses
                new ones (or requests exceed the transport's message limit). Add replicas or raise --max-episodes
                if the latency allows.

  - name: replicas of one job serve different models
    interval: 1m
    input_series:
      - series: 'atlasvla_model_info{job="atlasvla", instance="a:9464", checkpoint_id="c1", preset="tiny", runtime="onnx", precision="int8"}'
        values: "1x50"
      - series: 'atlasvla_model_info{job="atlasvla", instance="b:9464", checkpoint_id="c1", preset="tiny", runtime="onnx", precision="int8"}'
        values: "1x50"
      - series: 'atlasvla_model_info{job="atlasvla", instance="c:9464", checkpoint_id="c1", preset="tiny", runtime="onnx", precision="float32"}'
        values: "_x10 1x40"   # a third replica joins at 10 m in float32
      - series: 'atlasvla_model_info{job="other", instance="d:9464", checkpoint_id="c2", preset="tiny", runtime="torch", precision="float32"}'
        values: "1x50"      # another job's model: not compared with these
    alert_rule_test:
      - alertname: AtlasVLAReplicasDiffer
        eval_time: 9m     # one model so far
      - alertname: AtlasVLAReplicasDiffer
        eval_time: 30m    # differing for 20 m: pending
      - alertname: AtlasVLAReplicasDiffer
        eval_time: 45m
        exp_alerts:
          - exp_labels: {severity: ticket, job: atlasvla}
            exp_annotations:
              summary: "AtlasVLA job atlasvla serves 2 different models"
              description: >-
                Replicas of atlasvla have reported different checkpoints, runtimes or precisions
                (atlasvla_model_info) for 30 minutes, so a robot's actions depend on the replica its episode landed
                on. Expected while a rolling update runs, not longer.
