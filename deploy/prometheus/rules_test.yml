# promtool unit tests of every alert in rules.yml, on synthetic series: each alert fires
# on the series it is for, and stays silent on a near miss.
#   promtool test rules deploy/prometheus/rules_test.yml
rule_files:
  - rules.yml
evaluation_interval: 15s

tests:
  # NetmarlAgentDown: down from 45 s on; pending at 50 s, firing 30 s later.
  - interval: 15s
    input_series:
      - series: 'up{job="netmarl-agents",instance="agent-0:8080",agent="0"}'
        values: '1 1 1 0 0 0 0 0 0'
      - series: 'up{job="netmarl-agents",instance="agent-1:8080",agent="1"}'
        values: '1 1 1 1 1 1 1 1 1'
    alert_rule_test:
      - eval_time: 50s
        alertname: NetmarlAgentDown
        exp_alerts: []
      - eval_time: 1m45s
        alertname: NetmarlAgentDown
        exp_alerts:
          - exp_labels: {severity: page, job: netmarl-agents, instance: "agent-0:8080", agent: "0"}
            exp_annotations:
              summary: "agent 0 (agent-0:8080) does not answer its /metrics"
              runbook: docs/OPERATIONS.md#netmarlagentdown
    promql_expr_test:
      - expr: netmarl:agents_up:count
        eval_time: 1m45s
        exp_samples:
          - labels: 'netmarl:agents_up:count'
            value: 1

  # NetmarlMissingActionsRising: 2 missing actions per second for minutes.
  - interval: 15s
    input_series:
      - series: 'netmarl_plant_missing_actions_total{job="netmarl-plant",instance="plant:8080"}'
        values: '0+30x40'
    alert_rule_test:
      - eval_time: 3m
        alertname: NetmarlMissingActionsRising
        exp_alerts:
          - exp_labels: {severity: warn, job: netmarl-plant, instance: "plant:8080"}
            exp_annotations:
              summary: "the plant misses 2.0 actions per second"
              runbook: docs/OPERATIONS.md#netmarlmissingactionsrising
  # ... and a near miss: 0.2 per second (a lossy link the holds bridge).
  - interval: 15s
    input_series:
      - series: 'netmarl_plant_missing_actions_total{job="netmarl-plant",instance="plant:8080"}'
        values: '0+3x40'
    alert_rule_test:
      - eval_time: 9m
        alertname: NetmarlMissingActionsRising
        exp_alerts: []

  # NetmarlConsensusDrift: a plateau at 0.002 for 40 minutes (after the NaN a dashboard
  # exports before its first poll), then 0.05.
  - interval: 1m
    input_series:
      - series: 'netmarl_run_disagreement{job="netmarl-dashboard",instance="dashboard:8080"}'
        values: 'NaN 0.002x39 0.05x20'
    alert_rule_test:
      - eval_time: 43m
        alertname: NetmarlConsensusDrift
        exp_alerts: []
      - eval_time: 50m
        alertname: NetmarlConsensusDrift
        exp_alerts:
          - exp_labels: {severity: warn}
            exp_annotations:
              summary: "consensus disagreement 0.05, over 3x its recent plateau"
              runbook: docs/OPERATIONS.md#netmarlconsensusdrift
  # ... and a run that sits at 0.05 all along (its plateau): no alert.
  - interval: 1m
    input_series:
      - series: 'netmarl_run_disagreement{job="netmarl-dashboard",instance="dashboard:8080"}'
        values: '0.05x60'
    alert_rule_test:
      - eval_time: 50m
        alertname: NetmarlConsensusDrift
        exp_alerts: []

  # NetmarlRoundsCollapsed: the plant applies 100 rounds/s for 40 minutes, then 5.
  - interval: 15s
    input_series:
      - series: 'netmarl_plant_rounds_total{job="netmarl-plant",instance="plant:8080"}'
        values: '0+1500x160 240075+75x40'
      - series: 'netmarl_run_paused{job="netmarl-dashboard",instance="dashboard:8080"}'
        values: '0x200'
    alert_rule_test:
      - eval_time: 40m
        alertname: NetmarlRoundsCollapsed
        exp_alerts: []
      - eval_time: 46m
        alertname: NetmarlRoundsCollapsed
        exp_alerts:
          - exp_labels: {severity: page, job: netmarl-plant, instance: "plant:8080"}
            exp_annotations:
              summary: "the plant applies 5.0 rounds/s, under a quarter of its pace"
              runbook: docs/OPERATIONS.md#netmarlroundscollapsed
  # ... and the same slowdown while paused: no alert.
  - interval: 15s
    input_series:
      - series: 'netmarl_plant_rounds_total{job="netmarl-plant",instance="plant:8080"}'
        values: '0+1500x160 240075+75x40'
      - series: 'netmarl_run_paused{job="netmarl-dashboard",instance="dashboard:8080"}'
        values: '0x160 1x40'
    alert_rule_test:
      - eval_time: 46m
        alertname: NetmarlRoundsCollapsed
        exp_alerts: []

  # NetmarlRoleDown: the plant stops answering at 45 s.
  - interval: 15s
    input_series:
      - series: 'up{job="netmarl-plant",instance="plant:8080"}'
        values: '1 1 1 0 0 0 0 0 0'
      - series: 'up{job="netmarl-dashboard",instance="dashboard:8080"}'
        values: '1 1 1 1 1 1 1 1 1'
    alert_rule_test:
      - eval_time: 1m45s
        alertname: NetmarlRoleDown
        exp_alerts:
          - exp_labels: {severity: page, job: netmarl-plant, instance: "plant:8080"}
            exp_annotations:
              summary: "netmarl-plant plant:8080 does not answer its /metrics"
              runbook: docs/OPERATIONS.md#netmarlroledown

  # NetmarlCheckpointStale: the plant's rounds go on, its checkpoint on disk stops at 500
  # after 5 minutes (fires 10 + 1 minutes later); an agent that keeps checkpointing is fine.
  - interval: 1m
    input_series:
      - series: 'netmarl_plant_round{job="netmarl-plant",instance="plant:8080"}'
        values: '0+100x30'
      - series: 'netmarl_plant_checkpoint_on_disk_round{job="netmarl-plant",instance="plant:8080"}'
        values: '100+100x4 500x25'
      - series: 'netmarl_agent_rounds_total{job="netmarl-agents",instance="agent-0:8080",agent="0"}'
        values: '0+100x30'
      - series: 'netmarl_agent_checkpoint_on_disk_round{job="netmarl-agents",instance="agent-0:8080",agent="0"}'
        values: '0+100x30'
    alert_rule_test:
      - eval_time: 13m
        alertname: NetmarlCheckpointStale
        exp_alerts: []
      - eval_time: 17m
        alertname: NetmarlCheckpointStale
        exp_alerts:
          - exp_labels: {severity: warn, job: netmarl-plant, instance: "plant:8080"}
            exp_annotations:
              summary: "netmarl-plant plant:8080: rounds go on, no new checkpoint on disk"
              runbook: docs/OPERATIONS.md#netmarlcheckpointstale
  # ... and an agent whose checkpoint stalls while it keeps acting.
  - interval: 1m
    input_series:
      - series: 'netmarl_agent_rounds_total{job="netmarl-agents",instance="agent-3:8080",agent="3"}'
        values: '0+100x30'
      - series: 'netmarl_agent_checkpoint_on_disk_round{job="netmarl-agents",instance="agent-3:8080",agent="3"}'
        values: '100+100x2 300x27'
    alert_rule_test:
      - eval_time: 17m
        alertname: NetmarlCheckpointStale
        exp_alerts:
          - exp_labels: {severity: warn, job: netmarl-agents, instance: "agent-3:8080", agent: "3"}
            exp_annotations:
              summary: "netmarl-agents agent-3:8080: rounds go on, no new checkpoint on disk"
              runbook: docs/OPERATIONS.md#netmarlcheckpointstale

  # ... and a plant that never got a checkpoint to disk while it ran past 1,000 rounds.
  - interval: 1m
    input_series:
      - series: 'netmarl_plant_round{job="netmarl-plant",instance="plant:8080"}'
        values: '0+100x30'
    alert_rule_test:
      - eval_time: 9m
        alertname: NetmarlCheckpointStale
        exp_alerts: []
      - eval_time: 13m
        alertname: NetmarlCheckpointStale
        exp_alerts:
          - exp_labels: {severity: warn, job: netmarl-plant, instance: "plant:8080"}
            exp_annotations:
              summary: "netmarl-plant plant:8080: rounds go on, no new checkpoint on disk"
              runbook: docs/OPERATIONS.md#netmarlcheckpointstale

  # NetmarlRejectionsRising: agent 1 rejects one stale message per second; agent 2 one a minute.
  - interval: 1m
    input_series:
      - series: 'netmarl_agent_rejected_messages_total{job="netmarl-agents",instance="agent-1:8080",agent="1",reason="stale"}'
        values: '0+60x30'
      - series: 'netmarl_agent_rejected_messages_total{job="netmarl-agents",instance="agent-2:8080",agent="2",reason="sender"}'
        values: '0+1x30'
    alert_rule_test:
      - eval_time: 12m
        alertname: NetmarlRejectionsRising
        exp_alerts:
          - exp_labels: {severity: warn, job: netmarl-agents, instance: "agent-1:8080", agent: "1"}
            exp_annotations:
              summary: "netmarl-agents agent-1:8080 rejects 1.00 messages per second"
              runbook: docs/OPERATIONS.md#netmarlrejectionsrising
