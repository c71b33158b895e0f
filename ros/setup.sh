#!/usr/bin/env bash
# ROS 1 for the scene_aggregator node: installs Debian's ROS 1 packages when missing (needs root and
# apt), then generates the shelfscan_msgs Python module with genpy and makes the venv see it.
# Usage: bash ros/setup.sh VENV_PYTHON
set -euo pipefail
cd "$(dirname "$0")/.."
py=${1:-.venv/bin/python}
pkgs="ros-core rosbash python3-rospy python3-rosbag python3-genpy python3-genmsg python3-tf2-ros python3-tf2-msgs
      python3-sensor-msgs python3-geometry-msgs python3-std-msgs python3-std-srvs python3-message-filters
      python3-rostopic python3-rosservice ros-sensor-msgs python3-diagnostic-msgs"
missing=""
for p in $pkgs; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
if [ -n "$missing" ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "installing ROS 1 packages:$missing"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $missing >/dev/null
  else
    echo "ros/setup.sh: ROS 1 packages missing ($missing) and not root: the ROS node and its tests are unavailable" >&2
    exit 0
  fi
fi
out=build/ros/python/shelfscan_msgs
rm -rf "$out"
mkdir -p "$out/srv" "$out/msg"
includes="-Ishelfscan_msgs:ros/shelfscan_msgs/msg -Isensor_msgs:/usr/share/sensor_msgs/msg
          -Igeometry_msgs:/usr/share/geometry_msgs/msg -Istd_msgs:/usr/share/std_msgs/msg"
for msg in ros/shelfscan_msgs/msg/*.msg; do
  /usr/bin/python3 /usr/lib/genpy/genmsg_py.py -p shelfscan_msgs $includes -o "$out/msg" "$msg"
done
/usr/bin/python3 /usr/lib/genpy/genmsg_py.py --initpy -p shelfscan_msgs -o "$out/msg"
for srv in ros/shelfscan_msgs/srv/*.srv; do
  /usr/bin/python3 /usr/lib/genpy/gensrv_py.py -p shelfscan_msgs $includes -o "$out/srv" "$srv"
done
/usr/bin/python3 /usr/lib/genpy/gensrv_py.py --initpy -p shelfscan_msgs -o "$out/srv"
: > "$out/__init__.py"
site=$("$py" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
echo "$(pwd)/build/ros/python" > "$site/shelfscan_msgs.pth"
echo "shelfscan_msgs generated in build/ros/python"
