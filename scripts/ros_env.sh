# shellcheck shell=bash
# Source me:   source scripts/ros_env.sh
#
# Sets up the environment to run preterm-lung-sim ROS 2 processes:
#   * ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless you already set it
#     (DDS discovery then never leaves this machine; to widen, export
#     ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET and a ROS_DOMAIN_ID yourself);
#   * ROS_DOMAIN_ID, if unset, derived from the shell's pid (1..100, never 0)
#     so that parallel sessions on one machine do not see each other;
#   * activates .venv;
#   * in "system" mode (see scripts/setup.sh) sources /opt/ros/jazzy if no ROS
#     is sourced yet; in "wheels" mode puts .venv on AMENT_PREFIX_PATH /
#     CMAKE_PREFIX_PATH so ament_index finds the wheel-installed packages;
#   * sources ros2_ws/install/local_setup.bash (our workspace overlay).
#
# A Fast DDS profile restricted to loopback + shared memory is available at
# config/dds/fastdds_localhost.xml; it is NOT enabled here. To use it:
#   export FASTRTPS_DEFAULT_PROFILES_FILE="$PRETERM_REPO/config/dds/fastdds_localhost.xml"
#
# Works under `set -u`. Safe to source more than once.

_preterm_src="${BASH_SOURCE[0]:-$0}"
PRETERM_REPO="$(cd "$(dirname "$_preterm_src")/.." && pwd)"
export PRETERM_REPO
unset _preterm_src

export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
if [ -z "${ROS_DOMAIN_ID:-}" ]; then
    ROS_DOMAIN_ID=$(( ($$ % 100) + 1 ))
fi
export ROS_DOMAIN_ID

_preterm_mode=wheels
if [ -f "$PRETERM_REPO/.venv/preterm_ros_mode" ]; then
    _preterm_mode="$(cat "$PRETERM_REPO/.venv/preterm_ros_mode")"
fi
if [ "$_preterm_mode" = system ] && [ -z "${ROS_DISTRO:-}" ] && [ -f /opt/ros/jazzy/setup.bash ]; then
    # shellcheck disable=SC1091
    source /opt/ros/jazzy/setup.bash
fi

if [ -f "$PRETERM_REPO/.venv/bin/activate" ]; then
    # shellcheck disable=SC1091
    source "$PRETERM_REPO/.venv/bin/activate"
else
    echo "ros_env.sh: $PRETERM_REPO/.venv missing; run scripts/setup.sh (make setup)" >&2
fi

if [ "$_preterm_mode" = wheels ] && [ -n "${VIRTUAL_ENV:-}" ]; then
    case ":${AMENT_PREFIX_PATH:-}:" in
        *":$VIRTUAL_ENV:"*) ;;
        *) export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}" ;;
    esac
    case ":${CMAKE_PREFIX_PATH:-}:" in
        *":$VIRTUAL_ENV:"*) ;;
        *) export CMAKE_PREFIX_PATH="$VIRTUAL_ENV${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}" ;;
    esac
fi
unset _preterm_mode

if [ -f "$PRETERM_REPO/ros2_ws/install/local_setup.bash" ]; then
    # colcon's scripts reference unset variables; relax nounset while sourcing.
    case "$-" in *u*) _preterm_nounset=1; set +u ;; *) _preterm_nounset=0 ;; esac
    # shellcheck disable=SC1091
    source "$PRETERM_REPO/ros2_ws/install/local_setup.bash"
    [ "$_preterm_nounset" = 1 ] && set -u
    unset _preterm_nounset
else
    echo "ros_env.sh: ros2_ws/install missing; run scripts/setup.sh (make setup)" >&2
fi
