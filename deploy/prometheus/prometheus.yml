# Prometheus for a netmarl deployment: every role's /metrics, the recording and alert
# rules of rules.yml (runbook: docs/OPERATIONS.md).
#
# The targets come from files (file_sd), one job per role, so the same configuration
# serves any N and any layout: deploy/prometheus/live.py writes targets/<job>.json from a
# running compose stack (each container's address on its network and the port of its
# --http, with `role` and `agent` labels). Elsewhere, write the same files by hand:
# [{"targets": ["10.0.0.5:8080"], "labels": {"role": "agent", "agent": "0"}}].
# A secure run (netmarl keys) answers 401 without its HTTP reader token: add to every job
#   authorization: {credentials_file: /path/to/keys/http.token}
# (live.py --token-file does; docs/OPERATIONS.md, "Secure runs").
global:
  scrape_interval: 5s
  # Rules every second and a 2 s scrape timeout: an agent killed is seen down within one
  # scrape interval + 2 s, and its alert fires within its `for` + two scrape intervals
  # (deploy/prometheus/live.py measures it). A /metrics page is a few kB on a LAN.
  evaluation_interval: 1s
  scrape_timeout: 2s

rule_files:
  - rules.yml

scrape_configs:
  - job_name: netmarl-plant
    file_sd_configs: [{files: [targets/netmarl-plant.json], refresh_interval: 10s}]
  - job_name: netmarl-agents
    file_sd_configs: [{files: [targets/netmarl-agents.json], refresh_interval: 10s}]
  - job_name: netmarl-dashboard
    file_sd_configs: [{files: [targets/netmarl-dashboard.json], refresh_interval: 10s}]
  - job_name: netmarl-routers
    file_sd_configs: [{files: [targets/netmarl-routers.json], refresh_interval: 10s}]
