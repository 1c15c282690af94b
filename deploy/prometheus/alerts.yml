# Alert rules for the AtlasVLA policy service, loaded by prometheus.yml (rule_files).
#   promtool check rules deploy/prometheus/alerts.yml
#   promtool test rules deploy/prometheus/alerts_test.yml
# severity "page": robots are (or soon will be) unable to get actions; "ticket": look at it in working hours.
# Thresholds to adapt to a deployment: the step latency SLO (0.25 s p99, sized for the tiny preset on CPU),
# the error ratios and the episode headroom (90 % of --max-episodes).
groups:
  - name: atlasvla
    rules:
      - alert: AtlasVLATargetDown
        expr: up{job=~"atlasvla.*"} == 0
        for: 1m
        labels:
          severity: page
        annotations:
          summary: "AtlasVLA replica {{ $labels.instance }} is not answering /metrics scrapes"
          description: >-
            Prometheus has failed to scrape {{ $labels.instance }} (job {{ $labels.job }}) for 1 minute: the
            process is down, restarting or unreachable. Robots whose episodes lived there must start new episodes.

      - alert: AtlasVLANoTargets
        expr: absent(up{job=~"atlasvla.*"})
        for: 5m
        labels:
          severity: page
        annotations:
          summary: "No AtlasVLA replica is known to Prometheus"
          description: "No scrape target of an atlasvla job exists: service discovery or the scrape config is broken."

      - alert: AtlasVLANotServing
        expr: atlasvla_serving == 0
        for: 2m
        labels:
          severity: page
        annotations:
          summary: "AtlasVLA replica {{ $labels.instance }} reports NOT_SERVING"
          description: >-
            {{ $labels.instance }} is up but its health has been NOT_SERVING for 2 minutes (the model did not load,
            or a drain that should last seconds is stuck). New episodes there are refused.

      - alert: AtlasVLAStepLatencyP99High
        expr: >-
          histogram_quantile(0.99, sum by (job, instance, le) (rate(atlasvla_step_latency_seconds_bucket[5m])))
          > 0.25
        for: 10m
        labels:
          severity: page
        annotations:
          summary: "AtlasVLA step latency p99 {{ $value | humanizeDuration }} on {{ $labels.instance }} (SLO 250 ms)"
          description: >-
            The server-side step latency (request received to response ready) has had a 5-minute p99 above 0.25 s
            for 10 minutes. Check the queue / model breakdown on the dashboard: a long queue means too many
            episodes for this replica (scale out, lower --max-episodes), a slow model means CPU contention.

      - alert: AtlasVLAServerErrors
        expr: >-
          sum by (job, instance, code) (
            rate(atlasvla_errors_total{code=~"INTERNAL|UNKNOWN|DATA_LOSS|UNAVAILABLE|DEADLINE_EXCEEDED"}[5m])
          )
          / on (job, instance) group_left ()
          (
            sum by (job, instance) (rate(atlasvla_steps_total[5m]))
            + sum by (job, instance) (rate(atlasvla_errors_total[5m]))
          )
          > 0.01
        for: 5m
        labels:
          severity: page
        annotations:
          summary: "AtlasVLA {{ $labels.code }} errors on {{ $labels.instance }}: {{ $value | humanizePercentage }} of calls"
          description: >-
            More than 1 % of calls to {{ $labels.instance }} have failed with {{ $labels.code }} for 5 minutes.
            UNAVAILABLE comes with drains (restarts); lasting this long, the replica is failing.

      - alert: AtlasVLAEpisodesRefused
        expr: sum by (job, instance) (rate(atlasvla_errors_total{code="RESOURCE_EXHAUSTED"}[5m])) > 0
        for: 5m
        labels:
          severity: page
        annotations:
          summary: "AtlasVLA {{ $labels.instance }} refuses calls with RESOURCE_EXHAUSTED"
          description: >-
            {{ $labels.instance }} has answered RESOURCE_EXHAUSTED for 5 minutes: it holds --max-episodes
            episodes and refuses new ones (or requests exceed the transport's message limit). Add replicas or
            raise --max-episodes if the latency allows.

      - alert: AtlasVLAEpisodesNearLimit
        expr: >-
          sum by (job, instance) (atlasvla_active_episodes)
          / sum by (job, instance) (atlasvla_episode_limit)
          > 0.9
        for: 5m
        labels:
          severity: ticket
        annotations:
          summary: "AtlasVLA {{ $labels.instance }} holds {{ $value | humanizePercentage }} of its episode limit"
          description: >-
            Active episodes on {{ $labels.instance }} have stayed above 90 % of its episode limit (--max-episodes,
            or fewer when that many states would not fit in memory) for 5 minutes; new episodes will soon be refused
            with RESOURCE_EXHAUSTED.

      - alert: AtlasVLAClientErrors
        expr: >-
          sum by (job, instance, code) (
            rate(atlasvla_errors_total{code=~"INVALID_ARGUMENT|NOT_FOUND|FAILED_PRECONDITION|PERMISSION_DENIED|UNAUTHENTICATED|OUT_OF_RANGE"}[5m])
          )
          / on (job, instance) group_left ()
          (
            sum by (job, instance) (rate(atlasvla_steps_total[5m]))
            + sum by (job, instance) (rate(atlasvla_errors_total[5m]))
          )
          > 0.05
        for: 15m
        labels:
          severity: ticket
        annotations:
          summary: "AtlasVLA {{ $labels.code }} on {{ $labels.instance }}: {{ $value | humanizePercentage }} of calls"
          description: >-
            More than 5 % of calls have been refused with {{ $labels.code }} for 15 minutes: a robot sends bad
            requests, uses a wrong token, or keeps stepping episodes that expired or lived on another replica.

      - alert: AtlasVLAReplicasDiffer
        expr: count by (job) (count by (job, checkpoint_id, runtime, precision) (atlasvla_model_info == 1)) > 1
        for: 30m
        labels:
          severity: ticket
        annotations:
          summary: "AtlasVLA job {{ $labels.job }} serves {{ $value }} different models"
          description: >-
            Replicas of {{ $labels.job }} have reported different checkpoints, runtimes or precisions
            (atlasvla_model_info) for 30 minutes, so a robot's actions depend on the replica its episode landed on.
            Expected while a rolling update runs, not longer.
