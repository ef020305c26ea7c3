#!/usr/bin/env bash
# Checks the Prometheus configuration and rules of deploy/prometheus with promtool
# (Debian's `prometheus` package; scripts/setup.sh installs it as root): the config and
# the rules parse, every alert's unit tests in rules_test.yml pass, and every alert of
# rules.yml has a test in which it fires.
set -euo pipefail
cd "$(dirname "$0")"
command -v promtool >/dev/null || { echo "error: promtool not found: apt-get install prometheus (scripts/setup.sh does, as root)" >&2; exit 1; }
promtool check config prometheus.yml
promtool check rules rules.yml
promtool test rules rules_test.yml
python3 - <<'PY'
import re, sys
alerts = re.findall(r"^\s*- alert: (\w+)", open("rules.yml").read(), re.M)
tests = open("rules_test.yml").read()
# An alert counts as covered when a test block expects it to fire (non-empty exp_alerts).
fired = set(re.findall(r"alertname: (\w+)\n\s+exp_alerts:\n\s+- exp_labels", tests))
missing = [a for a in alerts if a not in fired]
if missing:
    sys.exit(f"error: alerts without a firing unit test in rules_test.yml: {missing}")
print(f"  SUCCESS: every alert of rules.yml ({len(alerts)}) fires in a unit test: {', '.join(alerts)}")
PY
