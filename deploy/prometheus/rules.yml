# Recording and alert rules for a netmarl run. Every alert's runbook line is in
# docs/OPERATIONS.md under the alert's name; promtool unit tests in rules_test.yml
# (`promtool test rules deploy/prometheus/rules_test.yml`, run by CI).
#
# Jobs (prometheus.yml): netmarl-plant, netmarl-agents (one target per agent, label
# `agent`), netmarl-dashboard (the run as a whole: rounds/s, disagreement, paused),
# netmarl-routers.
groups:
  - name: netmarl-recording
    rules:
      # Agents whose /metrics answers (0 when none does).
      - record: netmarl:agents_up:count
        expr: count(up{job="netmarl-agents"} == 1) or vector(0)
      # Actions missing when their round closed, per second.
      - record: netmarl:missing_actions:rate1m
        expr: rate(netmarl_plant_missing_actions_total{job="netmarl-plant"}[1m])
      # The run's consensus disagreement (RMS distance of the critics to their mean); the
      # NaN a dashboard exports before its first poll is left out (`>= 0`), so that it
      # cannot poison the plateau the drift alert compares with.
      - record: netmarl:disagreement
        expr: max(netmarl_run_disagreement{job="netmarl-dashboard"} >= 0)
      # Rounds the plant applies per second, from its own counter (a stalled plant reads 0
      # here, where the dashboard's rounds/s gauge would keep its last value).
      - record: netmarl:rounds:rate1m
        expr: rate(netmarl_plant_rounds_total{job="netmarl-plant"}[1m])
      # Messages rejected by each process, per second (agents by any reason, the plant).
      - record: netmarl:rejected:rate5m
        expr: >
          sum by (job, instance, agent) (rate(netmarl_agent_rejected_messages_total{job="netmarl-agents"}[5m]))
          or sum by (job, instance) (rate(netmarl_plant_rejected_messages_total{job="netmarl-plant"}[5m]))

  - name: netmarl-alerts
    rules:
      - alert: NetmarlAgentDown
        expr: up{job="netmarl-agents"} == 0
        for: 30s
        labels: {severity: page}
        annotations:
          summary: "agent {{ $labels.agent }} ({{ $labels.instance }}) does not answer its /metrics"
          runbook: docs/OPERATIONS.md#netmarlagentdown

      - alert: NetmarlRoleDown
        expr: up{job=~"netmarl-plant|netmarl-dashboard|netmarl-routers"} == 0
        for: 30s
        labels: {severity: page}
        annotations:
          summary: "{{ $labels.job }} {{ $labels.instance }} does not answer its /metrics"
          runbook: docs/OPERATIONS.md#netmarlroledown

      - alert: NetmarlMissingActionsRising
        expr: netmarl:missing_actions:rate1m > 1
        for: 1m
        labels: {severity: warn}
        annotations:
          summary: "the plant misses {{ $value | printf \"%.1f\" }} actions per second"
          runbook: docs/OPERATIONS.md#netmarlmissingactionsrising

      # Above three times its level of the half hour before, and not negligible.
      - alert: NetmarlConsensusDrift
        expr: >
          netmarl:disagreement > 3 * avg_over_time(netmarl:disagreement[30m] offset 10m)
          and netmarl:disagreement > 0.01
        for: 5m
        labels: {severity: warn}
        annotations:
          summary: "consensus disagreement {{ $value | printf \"%.3g\" }}, over 3x its recent plateau"
          runbook: docs/OPERATIONS.md#netmarlconsensusdrift

      # Under a quarter of the half hour before, unless the run is paused.
      - alert: NetmarlRoundsCollapsed
        expr: >
          netmarl:rounds:rate1m < 0.25 * avg_over_time(netmarl:rounds:rate1m[30m] offset 5m)
          unless on () max(netmarl_run_paused{job="netmarl-dashboard"}) == 1
        for: 2m
        labels: {severity: page}
        annotations:
          summary: "the plant applies {{ $value | printf \"%.1f\" }} rounds/s, under a quarter of its pace"
          runbook: docs/OPERATIONS.md#netmarlroundscollapsed

      # Rounds go on but no checkpoint reached the disk for 10 minutes (a kill -9 would
      # lose all of them), or over 1,000 rounds ran and none ever did. 10 minutes covers a
      # checkpoint every 100 rounds down to a 6 s round period. `offset 10m`: the series
      # existed 10 minutes ago, so a fresh start (or a fresh Prometheus) does not fire.
      - alert: NetmarlCheckpointStale
        expr: >
          (changes(netmarl_plant_checkpoint_on_disk_round{job="netmarl-plant"}[10m]) == 0
            and on (instance) (netmarl_plant_checkpoint_on_disk_round{job="netmarl-plant"} offset 10m)
            and on (instance) delta(netmarl_plant_round{job="netmarl-plant"}[10m]) > 0)
          or (changes(netmarl_agent_checkpoint_on_disk_round{job="netmarl-agents"}[10m]) == 0
            and on (instance) (netmarl_agent_checkpoint_on_disk_round{job="netmarl-agents"} offset 10m)
            and on (instance) rate(netmarl_agent_rounds_total{job="netmarl-agents"}[10m]) > 0)
          or (netmarl_plant_round{job="netmarl-plant"} > 1000
            unless on (instance) netmarl_plant_checkpoint_on_disk_round{job="netmarl-plant"})
          or (netmarl_agent_rounds_total{job="netmarl-agents"} > 1000
            unless on (instance) netmarl_agent_checkpoint_on_disk_round{job="netmarl-agents"})
        for: 1m
        labels: {severity: warn}
        annotations:
          summary: "{{ $labels.job }} {{ $labels.instance }}: rounds go on, no new checkpoint on disk"
          runbook: docs/OPERATIONS.md#netmarlcheckpointstale

      - alert: NetmarlRejectionsRising
        expr: netmarl:rejected:rate5m > 0.1
        for: 5m
        labels: {severity: warn}
        annotations:
          summary: "{{ $labels.job }} {{ $labels.instance }} rejects {{ $value | printf \"%.2f\" }} messages per second"
          runbook: docs/OPERATIONS.md#netmarlrejectionsrising
