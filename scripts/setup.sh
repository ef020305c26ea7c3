#!/usr/bin/env bash
# Installs what building and testing netmarl needs beyond the Rust toolchain.
# Idempotent; safe to run on every CI run. Today the workspace needs nothing else:
# fonts for the figures are embedded (the `dejavu` crate), plots are pure Rust.
set -euo pipefail
command -v cargo >/dev/null || { echo "error: cargo not found: install the Rust toolchain (rustup)" >&2; exit 1; }
