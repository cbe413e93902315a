"""Parameter declaration with descriptors, shared by every node."""
from __future__ import annotations

import math

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)

__all__ = ["declare", "ok", "refuse", "MODES", "EXECUTORS", "STAMPS"]

MODES = ("lockstep", "realtime")
#: realtime stamps: ROS time (wall clock since the epoch) or run time since t = 0
STAMPS = ("ros", "run")
EXECUTORS = ("events", "single")

_TYPES = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
          float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}


def declare(node, name: str, default, description: str, *, read_only: bool = False,
            lo=None, hi=None, step=None, choices=None, constraints: str = ""):
    """Declare ``name`` with a full ParameterDescriptor and return its (possibly overridden) value.

    ``lo``/``hi`` become an integer or floating-point range (rclpy refuses values outside it);
    ``choices`` is documented in ``additional_constraints`` and checked by the node's callback.
    """
    kind = type(default)
    desc = ParameterDescriptor(name=name, type=_TYPES[kind], description=description,
                               read_only=read_only)
    extra = [constraints] if constraints else []
    if choices:
        extra.append("one of: " + ", ".join(choices))
    if extra:
        desc.additional_constraints = "; ".join(extra)
    if lo is not None or hi is not None:
        if kind is int:
            desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi),
                                               step=int(step or 1))]
        elif kind is float:
            desc.floating_point_range = [FloatingPointRange(
                from_value=float(lo), to_value=float(hi), step=float(step or 0.0))]
    return node.declare_parameter(name, default, desc).value


def ok() -> SetParametersResult:
    return SetParametersResult(successful=True)


def refuse(reason: str) -> SetParametersResult:
    return SetParametersResult(successful=False, reason=reason)


def finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
