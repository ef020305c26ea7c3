#!/usr/bin/env bash
# Installs what building and testing netmarl needs beyond the Rust toolchain.
# Idempotent; safe to run on every CI run.
#  - the figures' font is embedded (the `dejavu` crate), plots are pure Rust;
#  - the link-cut test (tests/net.rs) cuts loopback links with iptables, and the chaos
#    suite (deploy/chaos/chaos.py) runs the host's iptables and ip in containers' namespaces;
#  - the dashboard's browser test (tests/py/dashboard_browser.py) drives Debian's
#    chromium through chromium-driver with selenium, and parses /metrics with
#    prometheus_client: Debian packages when missing and we are root (CI is), pip
#    packages from tests/py/requirements.txt;
#  - deploy/prometheus/check.sh checks the alert rules with promtool (Debian's prometheus);
#  - .ci/run replays `replicate --quick` on an emulated CPU without AVX (qemu-user's
#    qemu-x86_64 -cpu Nehalem) and compares its runs.json with the native run's;
#  - tests/py/zenoh_client.py reads a run's telemetry with eclipse-zenoh (PyPI), and
#    tests/py/python_plant.py runs examples/plant-python's plant on it.
set -euo pipefail
cd "$(dirname "$0")/.."
command -v cargo >/dev/null || { echo "error: cargo not found: install the Rust toolchain (rustup)" >&2; exit 1; }
command -v python3 >/dev/null || { echo "error: python3 not found (the dashboard's browser test needs it)" >&2; exit 1; }

missing=()
command -v iptables >/dev/null || missing+=(iptables)
command -v ip >/dev/null || missing+=(iproute2)          # the chaos suite's namespace preflight
command -v chromium >/dev/null || missing+=(chromium)
command -v chromedriver >/dev/null || missing+=(chromium-driver)
command -v promtool >/dev/null || missing+=(prometheus)     # deploy/prometheus/check.sh
command -v qemu-x86_64 >/dev/null || missing+=(qemu-user)  # .ci/run: the same bits on a CPU without AVX
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing ${missing[*]} (Debian packages)"
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y -q "${missing[@]}" >/dev/null 2>&1 || {
      apt-get update -q >/dev/null
      apt-get install -y -q "${missing[@]}" >/dev/null
    }
  else
    echo "note: missing ${missing[*]} and not root: install them (apt-get install ${missing[*]})," >&2
    echo "      or set NETMARL_SKIP_IPTABLES=1 to skip only the link-cut test" >&2
  fi
fi

if ! python3 -c "import prometheus_client, selenium, zenoh" 2>/dev/null; then
  echo "setup: installing the Python test clients (tests/py/requirements.txt)"
  python3 -m pip install -q --disable-pip-version-check -r tests/py/requirements.txt
fi
