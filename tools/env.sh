# Sourced by every entry point (./dlgpd, make targets, tests): venv, ROS workspace, loopback DDS.
# Values the user has already set are respected.
_DLGPD_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export DLGPD_ROOT="${DLGPD_ROOT:-$_DLGPD_ROOT}"
export VIRTUAL_ENV="$DLGPD_ROOT/.venv"
export PATH="$VIRTUAL_ENV/bin:$PATH"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
# The ros-wheels-bootstrapper re-executes Python once to set LD_LIBRARY_PATH; do it here instead.
_libs="$VIRTUAL_ENV/lib"
for d in "$VIRTUAL_ENV"/lib/python3.11/site-packages/ros_*.libs; do
  [ -d "$d" ] && _libs="$_libs:$d"
done
export LD_LIBRARY_PATH="$_libs${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export _ROS_WHEELS_BOOTSTRAP_COMPLETE=1
export AMENT_PREFIX_PATH="${AMENT_PREFIX_PATH:-$VIRTUAL_ENV}"
export CMAKE_PREFIX_PATH="${CMAKE_PREFIX_PATH:-$VIRTUAL_ENV}"
if [ -f "$DLGPD_ROOT/ros_ws/install/local_setup.bash" ]; then
  case $- in *u*) _dlgpd_nounset=1; set +u ;; *) _dlgpd_nounset= ;; esac
  # shellcheck disable=SC1091
  . "$DLGPD_ROOT/ros_ws/install/local_setup.bash"
  [ -n "$_dlgpd_nounset" ] && set -u
  unset _dlgpd_nounset
fi
unset _libs d _DLGPD_ROOT
