#!/usr/bin/env bash
# Builds the Crazyflie firmware with this project's on-board app (firmware-config/app_failsafe):
#
#   firmware-config/build.sh sitl [SOURCE] [--patch FILE]
#       the native (host) firmware that `groundstation sitl --firmware` and
#       `fly --firmware` fly: CMake and the host gcc, the app built in through
#       firmware-config/sitl/CMakeLists.txt. Prints the binary's path last.
#   firmware-config/build.sh cf2 [SOURCE]
#       the app for the real drone (ARM, the firmware's own make, gcc-arm-none-eabi):
#       fails on any compiler warning. Prints the path of cf2.bin last.
#
# SOURCE is a crazyflie-firmware checkout (for `sitl`, one with the SITL port applied,
# i.e. with sitl_make/) or a git bundle of one; a bundle is cloned, and --patch applied
# to the clone. Default: the vendored 2a18fc2 bundle and its SITL port beside this
# repository (../shared/vendor/, see its README), or $GS_FIRMWARE_SOURCE.
#
# Results are cached under ${CARGO_TARGET_DIR:-target}/firmware/, keyed by the
# firmware's commit and diff, the patch, the app's sources and this script: a second
# run with nothing changed prints the cached path at once.
#
# Needs: git, cmake, gcc, make, python3 (the firmware's version script) for `sitl`;
# gcc-arm-none-eabi and libnewlib-arm-none-eabi for `cf2` (Debian package names).
set -euo pipefail

here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/.." && pwd)"
vendor="$root/../shared/vendor"

usage() {
  sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//' >&2
  exit 2
}

[ $# -ge 1 ] || usage
target="$1"
shift
case "$target" in sitl | cf2) ;; *) usage ;; esac

source="${GS_FIRMWARE_SOURCE:-}"
patch=""
while [ $# -gt 0 ]; do
  case "$1" in
    --patch) patch="$2"; shift 2 ;;
    -h | --help) usage ;;
    *) source="$1"; shift ;;
  esac
done
if [ -z "$source" ]; then
  source="$vendor/crazyflie-firmware-2a18fc2.bundle"
  if [ "$target" = sitl ] && [ -z "$patch" ]; then
    patch="$vendor/crazyflie-firmware-sitl-port.patch"
  fi
fi
[ -e "$source" ] || { echo "firmware source $source: not found (give a crazyflie-firmware checkout or bundle)" >&2; exit 2; }
[ -z "$patch" ] || [ -f "$patch" ] || { echo "patch $patch: not found" >&2; exit 2; }
source="$(cd "$(dirname "$source")" && pwd)/$(basename "$source")"
[ -z "$patch" ] || patch="$(cd "$(dirname "$patch")" && pwd)/$(basename "$patch")"

need() {
  for tool in "$@"; do
    command -v "$tool" > /dev/null || { echo "$tool: not installed (needed to build the $target firmware)" >&2; exit 2; }
  done
}
need git make sha256sum
if [ "$target" = sitl ]; then need cmake gcc python3; else need arm-none-eabi-gcc; fi

out_root="${CARGO_TARGET_DIR:-$root/target}/firmware"
mkdir -p "$out_root"

# What the result depends on.
if [ -d "$source" ]; then
  fw_id="$(git -C "$source" rev-parse HEAD 2> /dev/null || echo nogit)-$(git -C "$source" diff HEAD 2> /dev/null | sha256sum | cut -c1-12)"
else
  fw_id="$(sha256sum < "$source" | cut -c1-16)"
fi
key="$(
  {
    echo "$target $fw_id"
    [ -z "$patch" ] || sha256sum < "$patch"
    (cd "$here" && find app_failsafe sitl -type f | sort | xargs sha256sum)
    sha256sum < "$0"
  } | sha256sum | cut -c1-16
)"
dir="$out_root/$target-$key"
product="$dir/cf2"
[ "$target" = cf2 ] && product="$dir/cf2.bin"
if [ -f "$product" ]; then
  echo "cached: $product" >&2
  echo "$product"
  exit 0
fi

rm -rf "$dir.tmp"
mkdir -p "$dir.tmp"
log="$dir.tmp/build.log"
fail() {
  echo "$1 (log: $log)" >&2
  tail -n 30 "$log" >&2
  exit 1
}

# The firmware tree: a checkout as it is, or a clone of the bundle with the patch.
if [ -d "$source" ] && [ -z "$patch" ]; then
  tree="$source"
else
  tree="$dir.tmp/crazyflie-firmware"
  git clone -q "$source" "$tree" >> "$log" 2>&1 || fail "cloning $source failed"
  if [ -n "$patch" ]; then
    patch -p1 -s -d "$tree" < "$patch" >> "$log" 2>&1 || fail "applying $patch failed"
  fi
fi

echo "building the $target firmware from $source${patch:+ with $(basename "$patch")} ..." >&2
if [ "$target" = sitl ]; then
  [ -f "$tree/sitl_make/CMakeLists.txt" ] || fail "$tree has no sitl_make/: apply the SITL port (--patch)"
  cmake -S "$here/sitl" -B "$dir.tmp/build" -DCRAZYFLIE_BASE="$tree" >> "$log" 2>&1 || fail "cmake failed"
  make -C "$dir.tmp/build" -j"$(nproc)" cf2 >> "$log" 2>&1 || fail "the native firmware did not build"
  cp "$dir.tmp/build/firmware/cf2" "$dir.tmp/cf2"
else
  # The firmware's own out-of-tree build, in a copy of the app's folder; -Werror is
  # the firmware's, and any warning left is a failure here too.
  cp -r "$here/app_failsafe" "$dir.tmp/app"
  # (its Makefile finds itself through $PWD, so it is run from there, not with make -C)
  (cd "$dir.tmp/app" && make -j"$(nproc)" CRAZYFLIE_BASE="$tree") >> "$log" 2>&1 || fail "the cf2 app build failed"
  if grep -n "warning:" "$log" >&2; then
    fail "the cf2 app build printed warnings"
  fi
  cp "$dir.tmp/app/build/cf2.bin" "$dir.tmp/cf2.bin"
  grep -E "^\s*(text|[0-9])" "$log" | tail -n 2 >&2 || true
fi
rm -rf "$dir"
mv "$dir.tmp" "$dir"
# The clone is not needed once built (the binary carries no path into it that it uses).
rm -rf "$dir/crazyflie-firmware" "$dir/app" "$dir/build"
echo "built: $product" >&2
echo "$product"
