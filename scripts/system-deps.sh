#!/usr/bin/env bash
# Install the Debian packages the project needs, only those that are missing.
# MuJoCo renders headless through EGL on Mesa's llvmpipe (MUJOCO_GL=egl).
# GStreamer serves RTSP and sends RTP for the video tests and the simulated vehicles
# (follower/sim/vehicles/camera_sender.py, run with Debian's /usr/bin/python3 for python3-gi; x264enc is in -ugly),
# and decodes the network camera for the daemon (follower/video/gst_decoder.py: avdec_h264 is in -libav,
# sdpdemux in -bad).
set -euo pipefail
packages=(libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0
  python3-gi gir1.2-gst-rtsp-server-1.0 gstreamer1.0-rtsp gstreamer1.0-tools
  gstreamer1.0-plugins-base gstreamer1.0-plugins-good gstreamer1.0-plugins-ugly gstreamer1.0-plugins-bad
  gstreamer1.0-libav)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -ne 0 ] && ! command -v sudo >/dev/null; then
  echo "missing Debian packages: ${missing[*]} (install them as root)" >&2
  exit 1
fi
SUDO=$([ "$(id -u)" -eq 0 ] && echo "" || echo sudo)
echo "installing Debian packages: ${missing[*]}"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
