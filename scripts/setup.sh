#!/usr/bin/env bash
# Installs what building and testing netmarl needs beyond the Rust toolchain.
# Idempotent; safe to run on every CI run.
#  - the figures' font is embedded (the `dejavu` crate), plots are pure Rust;
#  - the link-cut test (tests/net.rs) cuts loopback links with iptables: install it when
#    missing and we are root (CI is); otherwise say how to skip that one test.
set -euo pipefail
command -v cargo >/dev/null || { echo "error: cargo not found: install the Rust toolchain (rustup)" >&2; exit 1; }
if ! command -v iptables >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q iptables >/dev/null
  else
    echo "note: iptables is missing and we are not root: set NETMARL_SKIP_IPTABLES=1 to skip the link-cut test" >&2
  fi
fi
