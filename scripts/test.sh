#!/usr/bin/env bash
# The test command of the README: every test of the workspace, on a fresh machine.
# Installs what the tests need first (scripts/setup.sh), then runs them.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
cargo test --workspace --locked "$@"
