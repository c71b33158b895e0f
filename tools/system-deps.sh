#!/usr/bin/env bash
# Debian packages the tests use besides ROS (ros/setup.sh): Chromium for the report's page test.
# Installed when missing and root; otherwise those tests skip (CI fails them instead).
set -euo pipefail
if ! command -v chromium >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "installing chromium"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
  else
    echo "tools/system-deps.sh: chromium missing and not root: the report page test is unavailable" >&2
  fi
fi
