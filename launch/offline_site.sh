#!/usr/bin/env bash
# Packs a folder of wheels into one xz-compressed site-packages tree for a GPU machine without network
# access, where the tree is unpacked and put on PYTHONPATH. Wheels are zip (deflate) archives; their
# unpacked shared libraries compress about a third better with xz, which matters where what can be
# carried is capped (e.g. 64 MiB a call). No pip on the target: a wheel installs by unpacking.
# Usage: launch/offline_site.sh WHEEL_DIR OUT.tar.xz
#   target:  mkdir -p /tmp/site && tar xJf OUT.tar.xz -C /tmp/site && export PYTHONPATH=/tmp/site:$PWD
set -euo pipefail
wheels=${1:?usage: launch/offline_site.sh WHEEL_DIR OUT.tar.xz}
out=${2:?usage: launch/offline_site.sh WHEEL_DIR OUT.tar.xz}
ls "$wheels"/*.whl >/dev/null 2>&1 || { echo "offline_site: $wheels: expected *.whl files, found none" >&2; exit 1; }
tree=$(mktemp -d)
trap 'rm -rf "$tree"' EXIT
for w in "$wheels"/*.whl; do python3 -m zipfile -e "$w" "$tree"; done
tar cf - -C "$tree" . | xz -T0 -9 > "$out.partial"
mv "$out.partial" "$out"  # atomic: a killed run leaves no truncated archive under the final name
du -h "$out"
