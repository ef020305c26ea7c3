#!/usr/bin/env bash
# The benchmark suite, one command: `bench/run.sh` (full sizes, ~15 min on 2 cores) or
# `bench/run.sh --quick` (tiny sizes, the CI smoke run). Installs what it needs (numpy
# from bench/requirements.txt), builds the release binary, then prints, measured side by
# side in this run:
#  1. marl-core vs a vectorized numpy implementation of the same per-round math
#     (bench/core.py: verified on marl-core traces first, then interleaved timings);
#  2. the networked runtime: rounds/s and per-phase latency beside the zenoh hop floor
#     measured in the same run, RSS per agent, gossip bytes per agent per round
#     (`netmarl bench-net`).
# Output is also saved under target/bench/ (markdown + JSON).
#
# `--baseline BIN` (e.g. a release binary kept from before a change) times BIN beside
# this build in the same interleaved repetitions and, in a full run, also times
# `netmarl replicate` with its defaults on both (several more minutes).
set -euo pipefail
cd "$(dirname "$0")/.."
quick=0
baseline=()
while [ $# -gt 0 ]; do
  case "$1" in
    --quick) quick=1 ;;
    --baseline)
      [ $# -ge 2 ] || { echo "error: --baseline needs a binary" >&2; exit 2; }
      [ -x "$2" ] || { echo "error: --baseline $2 is not an executable" >&2; exit 2; }
      baseline=(--baseline "$(cd "$(dirname "$2")" && pwd)/$(basename "$2")"); shift ;;
    -h|--help) sed -n '2,15p' "$0"; exit 0 ;;
    *) echo "error: unknown argument $1 (use --quick, --baseline BIN or nothing)" >&2; exit 2 ;;
  esac
  shift
done
command -v cargo >/dev/null || { echo "error: cargo not found: install the Rust toolchain (rustup)" >&2; exit 1; }
command -v python3 >/dev/null || { echo "error: python3 not found" >&2; exit 1; }
if ! python3 -c "import numpy" 2>/dev/null; then
  echo "bench: installing numpy (bench/requirements.txt)"
  python3 -m pip install -q --disable-pip-version-check -r bench/requirements.txt
fi
echo "bench: building the release binary"
cargo build --release --locked -q
bin=target/release/netmarl
out=target/bench
mkdir -p "$out"
echo "bench: machine: $(nproc) CPUs, $(awk '/MemTotal/ {printf "%.0f GiB", $2/1048576}' /proc/meminfo), $(uname -sr), load $(cut -d' ' -f1-3 /proc/loadavg)"
if [ "$quick" = 1 ]; then
  python3 bench/core.py --bin "$bin" --quick "${baseline[@]}" --json "$out/core.json" | tee "$out/core.md"
  "$bin" bench-net --n 5 --secure-n 4 --processes-n 4 --rounds 200 --pings 200 2>"$out/net.log" | tee "$out/net.md"
else
  wall=()
  [ ${#baseline[@]} -gt 0 ] && wall=(--replicate-wall)
  python3 bench/core.py --bin "$bin" "${baseline[@]}" "${wall[@]}" --json "$out/core.json" | tee "$out/core.md"
  "$bin" bench-net 2>"$out/net.log" | tee "$out/net.md"
fi
echo "bench: done; tables in $out/core.md and $out/net.md (zenoh's log in $out/net.log)"
