#!/usr/bin/env bash
# Set up the development environment of preterm-lung-sim.
#
#   scripts/setup.sh          (or: make setup)
#
# Idempotent and fast when already done:
#   1. creates .venv (python3.11) unless it exists;
#   2. pip installs requirements.txt + `pip install -e src/preterm_lung_sim`
#      -- skipped when .venv/requirements.stamp matches a hash of
#      requirements.txt, setup.py/setup.cfg and the mode below;
#   3. rewrites the build-machine paths baked into the ROS wheels' CMake
#      exports (scripts/fix_ros_wheel_cmake.py, idempotent);
#   4. always runs the (incremental) colcon build of src/ into ros2_ws/.
#
# Two modes:
#   * wheels (default): ROS 2 Jazzy comes from the ros-jazzy-* PyPI wheels
#     installed into .venv; nothing outside the repo is touched.
#   * system: if a system ROS 2 is sourced (ROS_DISTRO set and
#     /opt/ros/$ROS_DISTRO exists), the pip ROS wheels are NOT installed.
#     .venv is created from the system python3 with --system-site-packages so
#     the sourced rclpy stays importable, only the non-ROS requirements are
#     pip installed, and colcon builds against the sourced install (using the
#     system colcon if there is one). Force a mode with
#     PRETERM_ROS_MODE=wheels|system.
#
# Everything this script runs uses ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
# (unless already set by the user) and an explicit ROS_DOMAIN_ID.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"

export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( ($$ % 100) + 1 ))}"
export PIP_DISABLE_PIP_VERSION_CHECK=1

VENV="$REPO/.venv"
PY="$VENV/bin/python"
STAMP="$VENV/requirements.stamp"

log() { printf '[setup] %s\n' "$*" >&2; }

# ---------------------------------------------------------------- mode
MODE="${PRETERM_ROS_MODE:-}"
if [[ -z "$MODE" ]]; then
    if [[ -n "${ROS_DISTRO:-}" && -d "/opt/ros/${ROS_DISTRO}" ]]; then
        MODE=system
    else
        MODE=wheels
    fi
fi
case "$MODE" in
    wheels|system) ;;
    *) log "PRETERM_ROS_MODE must be 'wheels' or 'system', got '$MODE'"; exit 2 ;;
esac
log "mode: $MODE"

# ---------------------------------------------------------------- venv
if [[ -f "$VENV/preterm_ros_mode" && "$(cat "$VENV/preterm_ros_mode")" != "$MODE" ]]; then
    log "existing .venv was made for mode '$(cat "$VENV/preterm_ros_mode")'; recreating"
    rm -rf "$VENV"
fi
if [[ ! -x "$PY" ]]; then
    if [[ "$MODE" == system ]]; then
        # Must be the interpreter the system ROS was built for.
        BASE_PY="${PRETERM_PYTHON:-/usr/bin/python3}"
        log "creating .venv from $BASE_PY (--system-site-packages)"
        "$BASE_PY" -m venv --system-site-packages "$VENV"
    else
        BASE_PY="${PRETERM_PYTHON:-python3.11}"
        command -v "$BASE_PY" >/dev/null || { log "$BASE_PY not found"; exit 1; }
        log "creating .venv from $BASE_PY"
        "$BASE_PY" -m venv "$VENV"
    fi
    echo "$MODE" > "$VENV/preterm_ros_mode"
fi

# ---------------------------------------------------------------- pip
HASH="$( { echo "mode=$MODE"; cat requirements.txt requirements-dev.txt src/preterm_lung_sim/setup.py \
          src/preterm_lung_sim/setup.cfg; } | sha256sum | cut -d' ' -f1)"
if [[ -f "$STAMP" && "$(cat "$STAMP")" == "$HASH" ]]; then
    log "requirements unchanged (stamp ok); skipping pip"
else
    rm -f "$STAMP"
    "$PY" -m pip install -q --upgrade "pip>=24"
    if [[ "$MODE" == system ]]; then
        # ROS, colcon and ROS build tooling come from the system install.
        REQ="$VENV/requirements.system.txt"
        grep -v -i -E '^(ros-|colcon-|catkin-pkg|empy|lark-parser|numpy)' requirements.txt > "$REQ"
        log "pip install (non-ROS requirements)"
        "$PY" -m pip install -q -r "$REQ"
    else
        log "pip install -r requirements.txt"
        "$PY" -m pip install -q -r requirements.txt
    fi
    log "pip install -r requirements-dev.txt (tests, lint, type check)"
    "$PY" -m pip install -q -r requirements-dev.txt
    log "pip install -e src/preterm_lung_sim"
    "$PY" -m pip install -q --no-deps --no-build-isolation -e src/preterm_lung_sim
    echo "$HASH" > "$STAMP"
fi

# ---------------------------------------------------------------- browser
# The bedside view's tests (tests/test_monitor_browser.py) drive Debian's chromium
# with Playwright for Python (requirements-dev.txt; launched with
# executable_path=/usr/bin/chromium: never `playwright install`, which downloads
# a browser build of its own).
if [[ ! -x /usr/bin/chromium ]]; then
    SUDO=""
    [[ "$(id -u)" == 0 ]] || SUDO="$(command -v sudo || true)"
    if command -v apt-get >/dev/null && { [[ "$(id -u)" == 0 ]] || [[ -n "$SUDO" ]]; }; then
        log "installing Debian's chromium (browser tests of the monitor)"
        $SUDO apt-get update -qq
        DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq chromium >&2
    else
        log "warning: /usr/bin/chromium missing and no apt-get as root: the monitor's browser tests will fail"
    fi
fi

# ---------------------------------------------------------------- colcon
# shellcheck disable=SC1091
source "$VENV/bin/activate"
if [[ "$MODE" == wheels ]]; then
    "$PY" scripts/fix_ros_wheel_cmake.py "$VENV" >&2
    export CMAKE_PREFIX_PATH="$VENV${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}"
    export AMENT_PREFIX_PATH="$VENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
    COLCON="$VENV/bin/colcon"
else
    COLCON="$(command -v colcon || true)"
    [[ -n "$COLCON" ]] || { log "system mode: colcon not found (apt install python3-colcon-common-extensions)"; exit 1; }
fi

mkdir -p ros2_ws
export COLCON_LOG_PATH="$REPO/ros2_ws/log"
log "colcon build"
"$COLCON" build --symlink-install --base-paths src \
    --build-base ros2_ws/build --install-base ros2_ws/install \
    --cmake-args -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release >&2

# ---------------------------------------------------------------- checks
for f in "$VENV/bin/preterm-lung" \
         ros2_ws/install/preterm_lung_sim/lib/preterm_lung_sim/patient_node \
         ros2_ws/install/setup.bash; do
    [[ -e "$f" ]] || { log "expected $f after setup, missing"; exit 1; }
done
log "done"
