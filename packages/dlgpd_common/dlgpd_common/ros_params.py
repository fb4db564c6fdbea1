"""Declare a node's parameters from a frozen config dataclass and read them back into it."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, TypeVar

from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node

T = TypeVar("T")


def declare_config(
    node: Node,
    config_cls: type[T],
    descriptions: dict[str, str],
    dynamic: dict[str, Callable[[Any], None]] | None = None,
) -> T:
    """Declare one parameter per dataclass field (default = field default), validate, freeze.

    Invalid values raise ``ValueError`` with the dataclass's reason, so a node fails at start-up
    with a clear message. Later ``set_parameters`` calls are validated the same way and, since
    the config is read once, rejected with a reason that says so - except the ``dynamic`` ones:
    a valid new value is handed to its callback (which may still refuse it by raising
    ``ValueError``) and takes effect while the node runs.
    """
    dynamic = dynamic or {}
    values: dict[str, Any] = {}
    for field in dataclasses.fields(config_cls):
        default = field.default
        if default is dataclasses.MISSING:
            default = field.default_factory()  # type: ignore[misc]
        if isinstance(default, tuple):
            default = list(default)
        descriptor = ParameterDescriptor(description=descriptions.get(field.name, ""))
        param = node.declare_parameter(field.name, default, descriptor)
        value = param.value
        if isinstance(default, float) and isinstance(value, int):
            value = float(value)
        if isinstance(field.default, tuple):
            value = tuple(value)
        values[field.name] = value
    config = config_cls(**values)

    def on_set(params: list) -> SetParametersResult:
        names = {f.name for f in dataclasses.fields(config_cls)}
        unknown = [
            p.name for p in params if p.name not in names and not node.has_parameter(p.name)
        ]
        if unknown:
            return SetParametersResult(
                successful=False, reason=f"unknown parameter(s) {[n[:40] for n in unknown]}"
            )
        updated = dict(values)
        for p in params:
            if p.name in names:
                updated[p.name] = p.value
        try:
            config_cls(**updated)
        except (TypeError, ValueError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        fixed = [p.name for p in params if p.name in names and p.name not in dynamic]
        if fixed:
            return SetParametersResult(
                successful=False,
                reason=f"{fixed} are read at start-up; restart the node"
                + (f" (changeable while running: {sorted(dynamic)})" if dynamic else ""),
            )
        for p in params:
            if p.name in dynamic:
                try:
                    dynamic[p.name](p.value)
                except ValueError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
                values[p.name] = p.value
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(on_set)
    return config
