"""Compare decoded ROS messages field by field, floats with a tolerance.

Floats that a transcendental function produced (yaw from arctan2, quaternions from
sin/cos) differ in their last bits between CPUs (numpy dispatches SIMD kernels by CPU
feature), so messages made on two machines are compared decoded, never byte for byte.
"""

from __future__ import annotations

import math
from typing import Any

FLOAT_ATOL = 1e-9  # absolute: positions in metres, quaternion components
FLOAT_RTOL = 1e-12


def _fields(msg: Any) -> dict[str, Any] | None:
    slots = getattr(type(msg), "__slots__", None)
    if slots:
        return {name: getattr(msg, name) for name in slots}
    if hasattr(msg, "__dict__"):
        return dict(vars(msg))
    return None


def messages_differ(a: Any, b: Any, where: str = "msg") -> str | None:
    """None if ``a`` and ``b`` are equal (floats within tolerance), else where they differ."""
    if isinstance(a, float) or isinstance(b, float):
        if not (isinstance(a, (int, float)) and isinstance(b, (int, float))):
            return f"{where}: {a!r} vs {b!r}"
        if math.isnan(a) and math.isnan(b):
            return None
        return None if math.isclose(a, b, rel_tol=FLOAT_RTOL, abs_tol=FLOAT_ATOL) else f"{where}: {a!r} vs {b!r}"
    if isinstance(a, (str, bytes, int, bool)) or a is None:
        return None if a == b and type(a) is type(b) else f"{where}: {a!r} vs {b!r}"
    if isinstance(a, (list, tuple)):
        if not isinstance(b, (list, tuple)) or len(a) != len(b):
            return f"{where}: lengths {len(a)} vs {len(b) if isinstance(b, (list, tuple)) else b!r}"
        for i, (x, y) in enumerate(zip(a, b)):
            d = messages_differ(x, y, f"{where}[{i}]")
            if d:
                return d
        return None
    fa, fb = _fields(a), _fields(b)
    if fa is None or fb is None:
        return None if a == b else f"{where}: {a!r} vs {b!r}"
    if sorted(fa) != sorted(fb):
        return f"{where}: fields {sorted(fa)} vs {sorted(fb)}"
    for name in fa:
        d = messages_differ(fa[name], fb[name], f"{where}.{name}")
        if d:
            return d
    return None
