#!/usr/bin/env bash
# The test command of the README: every test of the workspace, on a fresh machine.
# Installs what the tests need first (scripts/setup.sh), then runs:
#  1. `cargo test --workspace` (unit, simulator, CLI, multi-process network and
#     dashboard tests);
#  2. the dashboard seen from outside: /metrics through prometheus_client's parser and
#     the page in headless Chromium, with a screenshot in target/ci-artifacts/;
#  3. a standard zenoh client (eclipse-zenoh, PyPI) given only the plant's locator, then
#     only a router's, reading every agent's telemetry;
#  4. the Python plant of examples/plant-python driving real agents: its codec against the
#     Rust bytes, a replayed `netmarl sim --trace` bit for bit, `netmarl plant-check` on
#     both plants and on two broken ones, a learning run (tests/py/python_plant.py).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
cargo test --workspace --locked "$@"
echo "=== dashboard: Prometheus parser and headless browser (tests/py/dashboard_browser.py)"
python3 tests/py/dashboard_browser.py --bin target/debug/netmarl --screenshot target/ci-artifacts/dashboard.png
echo "=== a standard zenoh client reads the run's telemetry (tests/py/zenoh_client.py)"
python3 tests/py/zenoh_client.py --bin target/debug/netmarl --mode client
python3 tests/py/zenoh_client.py --bin target/debug/netmarl --mode client --router
echo "=== the Python plant drives real agents; plant-check on every plant (tests/py/python_plant.py)"
python3 tests/py/python_plant.py --bin target/debug/netmarl
