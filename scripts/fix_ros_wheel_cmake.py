#!/usr/bin/env python3
"""Rewrite build-machine paths baked into the ROS 2 PyPI wheels' CMake exports.

The ros-jazzy-* wheels are built in a manylinux container whose Python lives at
``/opt/python/cp311-cp311``.  Their ``*Export.cmake`` files therefore list that
interpreter's include dir and its numpy include dir as
INTERFACE_INCLUDE_DIRECTORIES, which breaks building interface packages
(rosidl_generator_py) against the wheels.  This script replaces those paths with
the running interpreter's Python include dir and ``numpy.get_include()``.

Idempotent: files that no longer contain a foreign path are left untouched.
Run it with the venv's python: ``.venv/bin/python scripts/fix_ros_wheel_cmake.py``.
"""
import os
import re
import sys
import sysconfig

import numpy

PY_INCLUDE = sysconfig.get_path("include")
NP_INCLUDE = numpy.get_include()

# Any absolute path containing "cp3XX-cp3XX" (the manylinux python prefix) that
# ends in a Python include dir or a numpy include dir.
_PY_RE = re.compile(r'/[^";\s]*cp3\d+-cp3\d+[^";\s]*/include/python3\.\d+')
_NP_RE = re.compile(r'/[^";\s]*cp3\d+-cp3\d+[^";\s]*/site-packages/numpy/(?:_core|core)/include')


def fix_tree(root):
    changed = 0
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            if not name.endswith(".cmake"):
                continue
            path = os.path.join(dirpath, name)
            try:
                with open(path, encoding="utf-8") as f:
                    text = f.read()
            except (OSError, UnicodeDecodeError):
                continue
            if "cp3" not in text:
                continue
            new = _NP_RE.sub(NP_INCLUDE, text)
            new = _PY_RE.sub(PY_INCLUDE, new)
            if new != text:
                with open(path, "w", encoding="utf-8") as f:
                    f.write(new)
                changed += 1
    return changed


def main(argv):
    prefix = argv[1] if len(argv) > 1 else sys.prefix
    share = os.path.join(prefix, "share")
    if not os.path.isdir(share):
        print(f"fix_ros_wheel_cmake: no {share}, nothing to do")
        return 0
    n = fix_tree(share)
    print(f"fix_ros_wheel_cmake: rewrote {n} CMake file(s) under {share}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
