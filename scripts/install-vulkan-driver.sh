#!/usr/bin/env bash
# Installs the Vulkan loader and Mesa's software Vulkan driver (lavapipe) for running NDVG
# without a GPU, e.g. the tests. On Debian 12 it takes Mesa 25 from bookworm-backports:
# its lavapipe compiles our shaders ~17x faster than bookworm's Mesa 22.3. The backports
# entry is derived from the machine's own Debian source list, so no mirror is hard-coded.
set -euo pipefail
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi

if [ -f /usr/share/vulkan/icd.d/lvp_icd.json ] && dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | grep -q '^25'; then
    echo "lavapipe (Mesa 25) already installed"
    exit 0
fi

export DEBIAN_FRONTEND=noninteractive
src=/etc/apt/sources.list.d/debian.sources
if grep -qs 'bookworm' "$src"; then
    sed -n '1,/^$/p' "$src" | sed 's/^Suites:.*/Suites: bookworm-backports/' | $SUDO tee /etc/apt/sources.list.d/backports.sources >/dev/null
    $SUDO apt-get update -q
    $SUDO apt-get install -y -q -t bookworm-backports mesa-vulkan-drivers libvulkan1
else
    $SUDO apt-get update -q
    $SUDO apt-get install -y -q mesa-vulkan-drivers libvulkan1
fi
