#!/usr/bin/env bash
# Set up skygraph on a fresh Debian machine: system libraries, .venv, the package.
# Safe to run again: every step checks before it installs.
set -euo pipefail
cd "$(dirname "$0")"

# open3d needs libusb at import; ffmpeg writes H.264 (OpenCV writes only mp4v);
# chromium renders report.html in the report tests.
need=()
for pkg in libusb-1.0-0 ffmpeg chromium; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  echo "setup: installing Debian packages: ${need[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
fi

[ -x .venv/bin/python ] || python3 -m venv .venv
# pip's build chatter goes to a log; it is shown only when the install fails.
log=.venv/setup.log
if ! { .venv/bin/python -m pip install --disable-pip-version-check --upgrade pip &&
       .venv/bin/python -m pip install --disable-pip-version-check -e ".[test]"; } >"$log" 2>&1; then
  tail -n 30 "$log"; echo "setup: pip install failed (full log: $log)"; exit 1
fi
.venv/bin/python -c "import skygraph, cv2, gtsam, open3d" || { echo "setup: the install is broken (see $log)"; exit 1; }
echo "setup: ready (.venv/bin/skygraph)"
