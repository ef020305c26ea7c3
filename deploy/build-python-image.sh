#!/usr/bin/env bash
# Builds the image netmarl-plant-py:local (the Python plant, examples/plant-python) the way
# build-image.sh builds netmarl:local: no registry, no base image, a staged root and
# `docker import`. The root holds this host's CPython (`python3`, or $NETMARL_PYTHON):
# the interpreter, its stdlib without test suites, IDLE, tkinter, ensurepip, lib2to3,
# distutils, the build config and the host's own site-packages, lib-dynload without its
# test, GUI and terminal modules, and the `ldd` closure (the loader included) of the
# interpreter and of every .so left; then eclipse-zenoh, pinned as in
# tests/py/requirements.txt, installed into the image's own site-packages (pip --target;
# the host's Python is not touched), and examples/plant-python/*.py in /plant. Every path
# is the host's (derived from sysconfig), so pyenv's Python and Debian's /usr one both work.
# Usage: deploy/build-python-image.sh   (run `python3` in the image: PATH has it)
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${NETMARL_PYTHON:-python3}"
IMAGE=netmarl-plant-py:local
ROOT=target/plant-py-root
ZENOH="$(grep -E '^eclipse-zenoh==' tests/py/requirements.txt)"
[ -n "$ZENOH" ] || { echo "error: no eclipse-zenoh pin in tests/py/requirements.txt" >&2; exit 1; }
# exe: the real interpreter (a venv's python is a symlink to it); stdlib; lib-dynload;
# site: the base interpreter's platlib (pyenv: lib/python3.X/site-packages, Debian:
# /usr/local/lib/python3.X/dist-packages), which site.py puts on sys.path.
eval "$("$PY" - <<'PY'
import os, sys, sysconfig
base = {"base": sys.base_prefix, "platbase": sys.base_exec_prefix,
        "installed_base": sys.base_prefix, "installed_platbase": sys.base_exec_prefix}
paths = sysconfig.get_paths(vars=base)
exe = os.path.realpath(getattr(sys, "_base_executable", None) or sys.executable)
print(f"EXE={exe!r} STDLIB={os.path.realpath(paths['stdlib'])!r} "
      f"DYNLOAD={os.path.realpath(sysconfig.get_config_var('DESTSHARED'))!r} "
      f"SITE={paths['platlib']!r} VER={sys.version.split()[0]!r}")
PY
)"
echo "build-python-image: CPython $VER ($EXE), $ZENOH"
rm -rf "$ROOT"
mkdir -p "$ROOT/data" "$ROOT/tmp" "$ROOT/etc" "$ROOT/plant" "$ROOT/usr/bin"
chmod 1777 "$ROOT/tmp"
mkdir -p "$ROOT$(dirname "$EXE")"
cp -L "$EXE" "$ROOT$EXE"
[ -x "$ROOT/usr/bin/python3" ] || ln -s "$EXE" "$ROOT/usr/bin/python3"
# The stdlib, pruned; bytecode kept only at the default optimisation level.
mkdir -p "$ROOT$STDLIB"
tar -C "$STDLIB" -c \
  --exclude=./test --exclude=./idlelib --exclude=./tkinter --exclude=./turtledemo \
  --exclude=./ensurepip --exclude=./lib2to3 --exclude=./distutils --exclude=./venv \
  --exclude=./pydoc_data --exclude=./unittest --exclude=./sqlite3 --exclude=./curses \
  --exclude=./dbm --exclude=./turtle.py --exclude='./config-*' --exclude=./site-packages \
  --exclude=./dist-packages --exclude=./lib-dynload --exclude='*.opt-1.pyc' \
  --exclude='*.opt-2.pyc' --exclude='*/tests' --exclude='*/idle_test' . | tar -C "$ROOT$STDLIB" -x
mkdir -p "$ROOT$DYNLOAD"
for so in "$DYNLOAD"/*.so; do
  case "$(basename "$so")" in
    _test*|_ctypes_test*|_xxtestfuzz*|xxlimited*|_xxsubinterpreters*|_tkinter*|_curses*|\
    readline*|_dbm*|_gdbm*|_sqlite3*|nis*|spwd*|ossaudiodev*|_crypt*) ;;
    *) cp -L "$so" "$ROOT$DYNLOAD/" ;;
  esac
done
# eclipse-zenoh (a binary wheel: no compiler, nothing else) into the image's site-packages.
mkdir -p "$ROOT$SITE"
"$PY" -m pip install -q --disable-pip-version-check --no-warn-script-location --root-user-action=ignore \
  --only-binary :all: --no-deps --target "$ROOT$SITE" "$ZENOH"
rm -rf "$ROOT$SITE"/bin
cp examples/plant-python/*.py "$ROOT/plant/"
# The shared objects the interpreter and every extension module link, loader included, at
# the paths they are looked up (DT_NEEDED of the copies, resolved on this host).
libs=$( { ldd "$EXE"; find "$ROOT$DYNLOAD" "$ROOT$SITE" -name '*.so*' -type f -exec ldd {} \; ; } 2>/dev/null \
  | grep -o '/[^ ]*' | grep -v "^$ROOT" | sort -u)
for lib in $libs; do
  [ -e "$ROOT$lib" ] && continue
  mkdir -p "$ROOT$(dirname "$lib")"
  cp -L "$lib" "$ROOT$lib"
done
# Symbols off the interpreter, libpython and the extension modules (pyenv's libpython
# carries them: 23 MB); the host's system libraries are left as they are. Only copies
# under $ROOT are touched.
for f in "$EXE" $(echo "$libs" | grep '/libpython') "${DYNLOAD}"/*.so $(cd "$ROOT" && find ".$SITE" -name '*.so' -type f | cut -c2-); do
  [ -f "$ROOT$f" ] && strip --strip-unneeded "$ROOT$f" 2>/dev/null || true
done
printf 'hosts: files dns\n' > "$ROOT/etc/nsswitch.conf"
printf 'root:x:0:0:root:/:/usr/bin/python3\n' > "$ROOT/etc/passwd"
OLD="$(docker image inspect -f '{{.Id}}' "$IMAGE" 2>/dev/null || true)"
tar -C "$ROOT" -c . | docker import \
  --change 'ENV PATH=/usr/bin:/bin' \
  --change 'ENV PYTHONUNBUFFERED=1' \
  --change 'ENV PYTHONDONTWRITEBYTECODE=1' \
  --change 'WORKDIR /data' \
  --change 'CMD ["python3", "/plant/plant.py", "--help"]' \
  - "$IMAGE" >/dev/null
# The image this one replaces, now untagged: removed unless a container still uses it.
if [ -n "$OLD" ] && [ "$OLD" != "$(docker image inspect -f '{{.Id}}' "$IMAGE")" ]; then
  docker image rm "$OLD" >/dev/null 2>&1 || true
fi
docker run --rm "$IMAGE" python3 -c 'import sys, zenoh, importlib.metadata as m
print(f"build-python-image: in the image: python {sys.version.split()[0]}, {sys.argv[1]} {m.version(sys.argv[1])}")' eclipse-zenoh
echo "build-python-image: $IMAGE ($(du -sh "$ROOT" | cut -f1) root, $(docker image inspect -f '{{.Size}}' "$IMAGE" | awk '{printf "%.0f MB", $1/1e6}') image: CPython, zenoh, $(echo "$libs" | wc -w) shared objects)"
