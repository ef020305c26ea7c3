#!/usr/bin/env bash
# Builds the image netmarl:local without a registry or a base image: a static binary
# (glibc, crt-static) in a staged root holding only itself, then `docker import`.
# Its own target dir (target/static): the RUSTFLAGS change would otherwise rebuild the
# normal build every time. Incremental: a rerun without changes takes seconds.
set -euo pipefail
cd "$(dirname "$0")/.."
TARGET=x86_64-unknown-linux-gnu
echo "build-image: static release build (first time: ~11 min on 2 cores)"
RUSTFLAGS="-C target-feature=+crt-static" cargo build --release --locked \
  --target "$TARGET" --target-dir target/static
BIN="target/static/$TARGET/release/netmarl"
ROOT=target/image-root
rm -rf "$ROOT"
mkdir -p "$ROOT/data" "$ROOT/tmp" "$ROOT/etc"
cp "$BIN" "$ROOT/netmarl"
strip "$ROOT/netmarl" 2>/dev/null || true
# Name lookups: files, then docker's DNS (glibc's built-in NSS modules).
printf 'hosts: files dns\n' > "$ROOT/etc/nsswitch.conf"
printf 'root:x:0:0:root:/:/netmarl\n' > "$ROOT/etc/passwd"
chmod 1777 "$ROOT/tmp"
# No RUST_LOG: the binary's default filter (protocol::secure::DEFAULT_LOG_FILTER) applies.
tar -C "$ROOT" -c . | docker import \
  --change 'ENTRYPOINT ["/netmarl"]' \
  --change 'WORKDIR /data' \
  - netmarl:local >/dev/null
echo "build-image: netmarl:local ($(du -h "$ROOT/netmarl" | cut -f1) binary)"
