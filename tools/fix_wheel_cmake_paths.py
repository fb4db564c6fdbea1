"""Rewrite the build machine's Python paths baked into the ROS wheels' CMake exports.

The ros-jazzy-* wheels ship CMake export files under ``$VIRTUAL_ENV/share/*/cmake/`` that name
``/opt/python/cp311-cp311/...`` (the wheel build host). colcon builds of our interfaces fail on
those paths, so this script rewrites them to this interpreter's include dir and numpy's include
dir. It is idempotent: a second run changes nothing and says so.
"""

from __future__ import annotations

import sys
import sysconfig
from pathlib import Path

import numpy

BUILD_HOST_PREFIX = "/opt/python/cp311-cp311"


def replacements() -> list[tuple[str, str]]:
    """Return (old, new) pairs, most specific first."""
    return [
        (
            f"{BUILD_HOST_PREFIX}/lib/python3.11/site-packages/numpy/_core/include",
            numpy.get_include(),
        ),
        (f"{BUILD_HOST_PREFIX}/include/python3.11", sysconfig.get_paths()["include"]),
    ]


def fix(prefix: Path) -> int:
    """Rewrite every CMake file below ``prefix/share``; return how many files changed."""
    changed = 0
    for path in sorted((prefix / "share").glob("*/cmake/*.cmake")):
        text = path.read_text(encoding="utf-8")
        if BUILD_HOST_PREFIX not in text:
            continue
        new = text
        for old, repl in replacements():
            new = new.replace(old, repl)
        if new != text:
            path.write_text(new, encoding="utf-8")
            changed += 1
    return changed


def main() -> int:
    prefix = Path(sys.prefix)
    changed = fix(prefix)
    print(f"fix_wheel_cmake_paths: {changed} CMake file(s) rewritten under {prefix}/share")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
