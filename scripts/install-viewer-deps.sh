#!/usr/bin/env bash
# System packages for the headless Rerun viewer (tests/viz/test_viewer_screenshot.py, `fltp viz screenshot`):
# Mesa's lavapipe Vulkan driver (software rendering, no GPU needed) and the Vulkan loader. Debian/Ubuntu.
# Run as root (CI) or with sudo. Without them the screenshot test is skipped with the reason.
set -euo pipefail
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends mesa-vulkan-drivers libvulkan1
ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null
echo "headless viewer deps installed (WGPU_BACKEND=vulkan uses lavapipe)"
