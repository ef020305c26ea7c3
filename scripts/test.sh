#!/usr/bin/env bash
# The test command of the README: every test of the workspace, on a fresh machine.
# Installs what the tests need first (scripts/setup.sh), then runs:
#  1. `cargo test --workspace` (unit, simulator, CLI, multi-process network and
#     dashboard tests);
#  2. the dashboard seen from outside: /metrics through prometheus_client's parser and
#     the page in headless Chromium, with a screenshot in target/ci-artifacts/.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
cargo test --workspace --locked "$@"
echo "=== dashboard: Prometheus parser and headless browser (tests/py/dashboard_browser.py)"
python3 tests/py/dashboard_browser.py --bin target/debug/netmarl --screenshot target/ci-artifacts/dashboard.png
