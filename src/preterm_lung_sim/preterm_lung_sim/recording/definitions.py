"""ROS 2 message definitions (``ros2msg`` schema text) for recording without ROS.

Standard message texts are embedded verbatim (from the official ``.msg``
files of Jazzy) so bags can be written with no ROS installation.  The
project's own messages are read at run time from the ament index
(``share/preterm_lung_msgs/msg``) or the source tree ``src/preterm_lung_msgs/msg``.

``schema_text`` produces the full concatenated definition in the rosbag2 /
MCAP ``ros2msg`` convention: the top-level text followed, for every
dependency, by a line of 80 ``=``, ``MSG: pkg/Type`` and that type's text.
"""

from __future__ import annotations

import os
import re
from functools import cache
from pathlib import Path

from preterm_lung_sim.interface import contract as c
from preterm_lung_sim.interface.contract import BREATH_METRICS as BREATH_METRICS
from preterm_lung_sim.interface.contract import CLOCK as CLOCK
from preterm_lung_sim.interface.contract import DIAGNOSTIC_ARRAY as DIAGNOSTIC_ARRAY
from preterm_lung_sim.interface.contract import FLOAT64 as FLOAT64
from preterm_lung_sim.interface.contract import RESPIRATORY_STATE as RESPIRATORY_STATE

SEPARATOR = "=" * 80

CUSTOM_PACKAGE = "preterm_lung_msgs"

_BUILTIN_TIME = """\
# This message communicates ROS Time, which is defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 1e9), to be added to the seconds component.
# e.g.
# The time -1.7 seconds is represented as {sec: -2, nanosec: 3e8}
# The time 1.7 seconds is represented as {sec: 1, nanosec: 7e8}
uint32 nanosec
"""

_HEADER = """\
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id
"""

_FLOAT64 = """\
# This was originally provided as an example message.
# It is deprecated as of Foxy
# It is recommended to create your own semantically meaningful message.
# However if you would like to continue using this please use the equivalent in example_msgs.

float64 data
"""

_CLOCK = """\
# This message communicates the current time.
#
# For more information, see https://design.ros2.org/articles/clock_and_time.html.
builtin_interfaces/Time clock
"""

_DIAGNOSTIC_ARRAY = """\
# This message is used to send diagnostic information about the state of the robot.
std_msgs/Header header # for timestamp
DiagnosticStatus[] status # an array of components being reported on
"""

_DIAGNOSTIC_STATUS = """\
# This message holds the status of an individual component of the robot.

# Possible levels of operations.
byte OK=0
byte WARN=1
byte ERROR=2
byte STALE=3

# Level of operation enumerated above.
byte level
# A description of the test/component reporting.
string name
# A description of the status.
string message
# A hardware unique string.
string hardware_id
# An array of values associated with the status.
KeyValue[] values
"""

_KEY_VALUE = """\
# What to label this value when reporting.
string key
# A value to track over time.
string value
"""

STANDARD_DEFINITIONS: dict[str, str] = {
    "builtin_interfaces/msg/Time": _BUILTIN_TIME,
    "std_msgs/msg/Header": _HEADER,
    "std_msgs/msg/Float64": _FLOAT64,
    "rosgraph_msgs/msg/Clock": _CLOCK,
    "diagnostic_msgs/msg/DiagnosticArray": _DIAGNOSTIC_ARRAY,
    "diagnostic_msgs/msg/DiagnosticStatus": _DIAGNOSTIC_STATUS,
    "diagnostic_msgs/msg/KeyValue": _KEY_VALUE,
}

#: Default topic -> type map of the patient (root namespace, fully qualified): the contract's.
TOPIC_TYPES: dict[str, str] = dict(c.RECORDED_TOPICS)

#: Command topics (latched: reliable, transient_local, depth 1), root-namespace names.
COMMAND_TOPICS: frozenset[str] = frozenset("/" + name for name in c.COMMAND_TOPICS)

_PRIMITIVES = frozenset(
    [
        "bool",
        "byte",
        "char",
        "float32",
        "float64",
        "int8",
        "uint8",
        "int16",
        "uint16",
        "int32",
        "uint32",
        "int64",
        "uint64",
        "string",
        "wstring",
    ]
)


class DefinitionError(LookupError):
    """A message definition could not be found or parsed."""


def normalize_type(msgtype: str) -> str:
    """Return ``pkg/msg/Type`` for ``pkg/Type`` or ``pkg/msg/Type``."""
    parts = msgtype.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    if len(parts) == 3 and parts[1] == "msg":
        return msgtype.strip()
    raise DefinitionError(f"not a message type name: {msgtype!r}")


def _short(msgtype: str) -> str:
    """``pkg/msg/Type`` -> ``pkg/Type`` (the form used after ``MSG:``)."""
    pkg, _, name = msgtype.split("/")
    return f"{pkg}/{name}"


def _candidate_dirs(package: str) -> list[Path]:
    """Directories that may hold ``<Type>.msg`` files of ``package``."""
    dirs: list[Path] = []
    env = os.environ.get("PRETERM_LUNG_MSGS_DIR")
    if env and package == CUSTOM_PACKAGE:
        dirs.append(Path(env))
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if prefix:
            dirs.append(Path(prefix) / "share" / package / "msg")
    here = Path(__file__).resolve()
    # .../src/preterm_lung_sim/preterm_lung_sim/recording/definitions.py -> .../src
    if len(here.parents) > 3:
        dirs.append(here.parents[3] / package / "msg")
    return dirs


@cache
def message_text(msgtype: str) -> str:
    """Return the ``.msg`` text of one type (no dependencies)."""
    msgtype = normalize_type(msgtype)
    if msgtype in STANDARD_DEFINITIONS:
        return STANDARD_DEFINITIONS[msgtype]
    pkg, _, name = msgtype.split("/")
    for directory in _candidate_dirs(pkg):
        path = directory / f"{name}.msg"
        if path.is_file():
            return path.read_text(encoding="utf-8")
    raise DefinitionError(f"no definition found for {msgtype}")


def _field_types(text: str, package: str) -> list[str]:
    """Complex (non-primitive) field types referenced by a ``.msg`` text."""
    found: list[str] = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line or line.startswith("---"):
            continue
        ftype = line.split()[0]
        base = re.sub(r"\[.*\]$", "", ftype)
        base = re.sub(r"<=\d+$", "", base)
        if base in _PRIMITIVES or base.startswith(("string<=", "wstring<=")):
            continue
        if base == "Header":
            found.append("std_msgs/msg/Header")
        elif "/" in base:
            found.append(normalize_type(base))
        else:
            found.append(f"{package}/msg/{base}")
    return found


def dependencies(msgtype: str) -> list[str]:
    """All complex types ``msgtype`` depends on, depth-first, without duplicates."""
    order: list[str] = []

    def visit(current: str) -> None:
        pkg = current.split("/")[0]
        for dep in _field_types(message_text(current), pkg):
            if dep not in order:
                order.append(dep)
                visit(dep)

    visit(normalize_type(msgtype))
    return order


@cache
def schema_text(msgtype: str) -> str:
    """Full concatenated ``ros2msg`` definition of ``msgtype`` as rosbag2 writes it."""
    msgtype = normalize_type(msgtype)
    parts = [message_text(msgtype).rstrip("\n")]
    for dep in dependencies(msgtype):
        parts.append(f"{SEPARATOR}\nMSG: {_short(dep)}\n{message_text(dep).rstrip(chr(10))}")
    return "\n".join(parts) + "\n"
