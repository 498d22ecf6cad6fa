#!/usr/bin/env bash
# Install what the headless Rerun viewer test (tests/test_viewer.py) needs:
# a software Vulkan driver (Mesa lavapipe) so `rerun --headless` finds a graphics
# adapter under WGPU_BACKEND=vulkan.  Debian/Ubuntu, apt-get based, idempotent:
# a second run installs nothing and does not touch the network.
#
#   .ci/install-viewer-deps.sh          # install if missing
#   .ci/install-viewer-deps.sh --check  # exit 0 iff everything is present, install nothing
#
# Without root (and without sudo) it prints what is missing and exits 0, so the
# test is skipped with a reason instead of CI failing here.
set -euo pipefail

PACKAGES=(mesa-vulkan-drivers libvulkan1)

missing=()
for pkg in "${PACKAGES[@]}"; do
    if ! dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed"; then
        missing+=("$pkg")
    fi
done

lavapipe_icd() {
    ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1
}

if [[ ${#missing[@]} -eq 0 ]] && lavapipe_icd; then
    echo "install-viewer-deps: already installed: ${PACKAGES[*]}"
    exit 0
fi

if [[ "${1:-}" == "--check" ]]; then
    echo "install-viewer-deps: missing: ${missing[*]:-lavapipe ICD}"
    exit 1
fi

if ! command -v apt-get >/dev/null 2>&1; then
    echo "install-viewer-deps: no apt-get on this machine; install ${missing[*]} by hand" >&2
    exit 0
fi

SUDO=()
if [[ "$(id -u)" -ne 0 ]]; then
    if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
        SUDO=(sudo -n)
    else
        echo "install-viewer-deps: not root and no passwordless sudo; missing: ${missing[*]}" >&2
        echo "install-viewer-deps: the viewer test will be skipped" >&2
        exit 0
    fi
fi

export DEBIAN_FRONTEND=noninteractive
"${SUDO[@]}" apt-get update -qq
"${SUDO[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]:-${PACKAGES[@]}}"

if lavapipe_icd; then
    echo "install-viewer-deps: installed ${missing[*]:-${PACKAGES[*]}}"
else
    echo "install-viewer-deps: installed, but no lavapipe ICD under /usr/share/vulkan/icd.d" >&2
    exit 1
fi
