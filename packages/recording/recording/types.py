"""A rosbags typestore with ROS 2 Jazzy's types plus the dlgpd_interfaces messages."""

from __future__ import annotations

import functools
import os
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

INTERFACES = "dlgpd_interfaces"


def interface_msg_dir() -> Path:
    """Directory of the dlgpd_interfaces .msg files: installed share dir, else the source tree."""
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        candidate = Path(prefix) / "share" / INTERFACES / "msg"
        if prefix and candidate.is_dir():
            return candidate
    root = os.environ.get("DLGPD_ROOT")
    bases = [Path(root)] if root else []
    bases += list(Path(__file__).resolve().parents)
    for base in bases:
        candidate = base / "ros_ws" / "src" / INTERFACES / "msg"
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(
        f"cannot find the {INTERFACES} message definitions; run `make setup` and source "
        "ros_ws/install/local_setup.bash (or set DLGPD_ROOT to the repository)"
    )


@functools.lru_cache(maxsize=1)
def typestore() -> Typestore:
    """Jazzy's standard types and ours, registered from the .msg text."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for path in sorted(interface_msg_dir().glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"{INTERFACES}/msg/{path.stem}"))
    store.register(types)
    return store
