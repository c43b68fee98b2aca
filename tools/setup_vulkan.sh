#!/usr/bin/env bash
# Provide SAPIEN with a Vulkan device. Where one works already (a GPU driver, or a system
# lavapipe SAPIEN accepts) this does nothing. Otherwise it fetches Mesa's lavapipe from the
# distribution's backports suite into .vendor/vulkan without touching the system: a private
# apt state, the archive URI read from this machine's own apt sources, `apt-get download`
# and `dpkg-deb -x`. topic_rl.envs.vulkan points SAPIEN at the result automatically.
set -euo pipefail
cd "$(dirname "$0")/.."
PYBIN=${1:-.venv/bin/python}
DEST=${TOPIC_RL_VULKAN_DIR:-$PWD/.vendor/vulkan}

probe() {
  # Prints the device summary; exits non-zero when SAPIEN finds no supported device.
  "$PYBIN" -c "from topic_rl.envs.vulkan import check_device; raise SystemExit(check_device())"
}

mkdir -p "$DEST"
if [ -f "$DEST/icd.json" ] && probe >/dev/null 2>&1; then
  echo lavapipe > "$DEST/mode"
  echo "vulkan: project lavapipe in $DEST works"; exit 0
fi
if TOPIC_RL_VULKAN_DIR=/nonexistent probe >/dev/null 2>&1; then
  echo system > "$DEST/mode"
  echo "vulkan: a working device exists already; nothing to do"; exit 0
fi
rm -f "$DEST/mode"

command -v apt-get >/dev/null || { echo "vulkan: no working Vulkan device and no apt-get; install a Vulkan driver (Mesa >= 24 lavapipe or a GPU driver)" >&2; exit 1; }
. /etc/os-release
codename=${VERSION_CODENAME:?cannot read VERSION_CODENAME from /etc/os-release}
# The archive URI this machine already uses for its main suite (deb822 or one-line format).
uri=$(awk -v s="$codename" '
  /^URIs:/ {u=$2} /^Suites:/ {for (i=2;i<=NF;i++) if ($i==s && u!="") {print u; exit}}' \
  /etc/apt/sources.list.d/*.sources 2>/dev/null || true)
if [ -z "$uri" ]; then
  uri=$(awk -v s="$codename" '$1=="deb" && $3==s {print $2; exit}' /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null || true)
fi
[ -n "$uri" ] || { echo "vulkan: found no apt source for suite $codename in /etc/apt; add one or install a Vulkan driver" >&2; exit 1; }
# the keyring that source is signed with, also from the machine's own configuration
keyring=$(awk -v u="$uri" '/^URIs:/ {m=($2==u)} m && /^Signed-By:/ {print $2; exit}' \
  /etc/apt/sources.list.d/*.sources 2>/dev/null || true)
[ -n "$keyring" ] || keyring=/usr/share/keyrings/debian-archive-keyring.gpg

work="$DEST/.apt"
rm -rf "$work" "$DEST/root.partial"
mkdir -p "$work/lists/partial" "$work/cache/archives/partial" "$work/sources" "$DEST/root.partial"
printf 'Types: deb\nURIs: %s\nSuites: %s %s-backports\nComponents: main\nSigned-By: %s\n' \
  "$uri" "$codename" "$codename" "$keyring" > "$work/sources/vk.sources"
APT=(-o Dir::Etc::SourceList=/dev/null -o "Dir::Etc::SourceParts=$work/sources"
     -o "Dir::State::Lists=$work/lists" -o "Dir::Cache=$work/cache"
     -o Debug::NoLocking=1 -o APT::Sandbox::User=root)
apt-get "${APT[@]}" -q update >/dev/null
bp="$codename-backports"
# lavapipe and the newer libdrm it needs from backports; the loader and any library the
# system lacks from the main suite.
pkgs=("mesa-vulkan-drivers/$bp" "libdrm2/$bp" "libdrm-amdgpu1/$bp" "libdrm-common/$bp")
deps=$(apt-cache "${APT[@]}" depends --recurse --no-recommends --no-suggests --no-conflicts \
        --no-breaks --no-replaces --no-enhances --no-pre-depends "mesa-vulkan-drivers/$bp" 2>/dev/null \
        | grep -E '^[a-z0-9]' | sort -u)
for d in $deps libvulkan1; do
  case "$d" in mesa-vulkan-drivers|libdrm2|libdrm-amdgpu1|libdrm-common|libc6|libgcc-s1|libstdc++6) continue;; esac
  if ! dpkg-query -W -f='${Status}' "$d" 2>/dev/null | grep -q "ok installed"; then
    pkgs+=("$d")
  fi
done
( cd "$work/cache" && apt-get "${APT[@]}" -q download "${pkgs[@]}" >/dev/null )
for deb in "$work"/cache/*.deb; do dpkg-deb -x "$deb" "$DEST/root.partial"; done
lib=$(dirname "$(find "$DEST/root.partial" -name libvulkan_lvp.so | head -n 1)")
[ -n "$lib" ] || { echo "vulkan: libvulkan_lvp.so missing from the downloaded packages" >&2; exit 1; }
rm -rf "$DEST/root"; mv "$DEST/root.partial" "$DEST/root"
libdir="$DEST/root${lib#"$DEST/root.partial"}"
cat > "$DEST/icd.json.tmp" <<JSON
{"file_format_version": "1.0.0",
 "ICD": {"library_path": "$libdir/libvulkan_lvp.so", "api_version": "1.3.0"}}
JSON
echo "$libdir" > "$DEST/libdir.tmp"
mv "$DEST/libdir.tmp" "$DEST/libdir"
mv "$DEST/icd.json.tmp" "$DEST/icd.json"   # written last: its presence means complete
rm -rf "$work"
probe || { echo "vulkan: SAPIEN still finds no device with $DEST/icd.json" >&2; exit 1; }
echo lavapipe > "$DEST/mode"
echo "vulkan: lavapipe provisioned in $DEST"
