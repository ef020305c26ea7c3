#!/usr/bin/env bash
# Builds the image netmarl:local without a registry or a base image: the release binary
# and the four shared objects it links (the dynamic loader, libc, libm, libgcc_s, copied
# from this build host, so they are the ones it was linked against) in a staged root,
# then `docker import`. It reuses target/release: a build the tests, `replicate` and the
# benchmarks make anyway (a static glibc build had its own target dir and took ~11 min
# from cold on 2 cores, a third of CI's docker stage). glibc >= 2.34 carries the `files`
# and `dns` name services inside libc.so.6, so service names resolve with nothing else.
set -euo pipefail
cd "$(dirname "$0")/.."
echo "build-image: release build (reused when up to date)"
cargo build --release --locked -p netmarl
BIN=target/release/netmarl
ROOT=target/image-root
rm -rf "$ROOT"
mkdir -p "$ROOT/data" "$ROOT/tmp" "$ROOT/etc"
cp "$BIN" "$ROOT/netmarl"
strip "$ROOT/netmarl" 2>/dev/null || true
# The loader and the libraries the binary links, at the paths it looks them up.
for lib in $(ldd "$BIN" | grep -o '/[^ ]*'); do
  mkdir -p "$ROOT$(dirname "$lib")"
  cp -L "$lib" "$ROOT$lib"
done
# Name lookups: files, then docker's DNS (glibc's built-in NSS modules).
printf 'hosts: files dns\n' > "$ROOT/etc/nsswitch.conf"
printf 'root:x:0:0:root:/:/netmarl\n' > "$ROOT/etc/passwd"
chmod 1777 "$ROOT/tmp"
# No RUST_LOG: the binary's default filter (protocol::secure::DEFAULT_LOG_FILTER) applies.
tar -C "$ROOT" -c . | docker import \
  --change 'ENTRYPOINT ["/netmarl"]' \
  --change 'WORKDIR /data' \
  - netmarl:local >/dev/null
echo "build-image: netmarl:local ($(du -sh "$ROOT" | cut -f1) root: binary and $(ldd "$BIN" | grep -c '/') shared objects)"
