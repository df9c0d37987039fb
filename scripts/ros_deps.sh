#!/usr/bin/env bash
# Install Debian's ROS 1 packages that deepexplore.ros and tests/test_ros.py need, if any is
# missing (idempotent, quiet). The list is deepexplore.ros.APT_PACKAGES: ros-base, the message
# and tf2 packages, actionlib, dynamic_reconfigure (runtime parameters) and rosbash (rosrun,
# roscd). With --rviz also RViz and Xvfb (for sim.launch rviz:=true on a machine without a
# display, and the RViz test). Needs root (or sudo).
set -euo pipefail
cd "$(dirname "$0")/.."
pkgs=$(.venv/bin/python -c "from deepexplore.ros import APT_PACKAGES; print(' '.join(APT_PACKAGES))")
for arg in "$@"; do
  case "$arg" in
    --rviz) pkgs="$pkgs rviz xvfb" ;;
    *) echo "usage: $0 [--rviz]" >&2; exit 2 ;;
  esac
done
# shellcheck disable=SC2086
if dpkg -s $pkgs >/dev/null 2>&1; then
  exit 0
fi
sudo=""
if [ "$(id -u)" != 0 ]; then sudo=sudo; fi
export DEBIAN_FRONTEND=noninteractive
$sudo apt-get update -qq
# shellcheck disable=SC2086
$sudo apt-get install -y -qq --no-install-recommends $pkgs >/dev/null
