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
      # Agents whose /metrics answers.
      - record: netmarl:agents_up:count
        expr: count(up{job="netmarl-agents"} == 1)
      # Actions missing when their round closed, per second.
      - record: netmarl:missing_actions:rate1m
        expr: rate(netmarl_plant_missing_actions_total{job="netmarl-plant"}[1m])
      # The run's consensus disagreement (RMS distance of the critics to their mean).
      - record: netmarl:disagreement
        expr: max(netmarl_run_disagreement{job="netmarl-dashboard"})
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

      # Under a quarter of the half hour before, while not paused.
      - alert: NetmarlRoundsCollapsed
        expr: >
          netmarl_run_rounds_per_second{job="netmarl-dashboard"}
            < 0.25 * avg_over_time(netmarl_run_rounds_per_second{job="netmarl-dashboard"}[30m] offset 5m)
          and on (instance) netmarl_run_paused{job="netmarl-dashboard"} == 0
        for: 2m
        labels: {severity: page}
        annotations:
          summary: "the run is at {{ $value | printf \"%.1f\" }} rounds/s, under a quarter of its pace"
          runbook: docs/OPERATIONS.md#netmarlroundscollapsed

      # Rounds go on but no checkpoint reached the disk for 10 minutes (a kill -9 would
      # lose all of them). 10 minutes covers a checkpoint every 100 rounds down to a
      # 6 s round period.
      - alert: NetmarlCheckpointStale
        expr: >
          (changes(netmarl_plant_checkpoint_on_disk_round{job="netmarl-plant"}[10m]) == 0
            and on (instance) delta(netmarl_plant_round{job="netmarl-plant"}[10m]) > 0)
          or (changes(netmarl_agent_checkpoint_on_disk_round{job="netmarl-agents"}[10m]) == 0
            and on (instance) rate(netmarl_agent_rounds_total{job="netmarl-agents"}[10m]) > 0)
        for: 1m
        labels: {severity: warn}
        annotations:
          summary: "{{ $labels.job }} {{ $labels.instance }}: no checkpoint on disk for 10 minutes while rounds go on"
          runbook: docs/OPERATIONS.md#netmarlcheckpointstale

      - alert: NetmarlRejectionsRising
        expr: netmarl:rejected:rate5m > 0.1
        for: 5m
        labels: {severity: warn}
        annotations:
          summary: "{{ $labels.job }} {{ $labels.instance }} rejects {{ $value | printf \"%.2f\" }} messages per second"
          runbook: docs/OPERATIONS.md#netmarlrejectionsrising
