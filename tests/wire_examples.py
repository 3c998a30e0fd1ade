"""Examples of wire payloads: one bad payload per validation rule, and a valid target to start from.

The single catalogue of bad input: the wire tests, the service tests and the scripted regression
session (``scripts/record_regression_set.py``) all send these, so every rule is exercised end to end.
Each entry: ``(name, payload bytes, field the error must name, fragment its message must contain)``.
"""

from __future__ import annotations

import numpy as np

from service.edge.wire import pack


def valid(**over: object) -> dict:
    """A valid TargetPose map (the straight instrument's tip) with ``over`` replacing fields."""
    msg: dict[str, object] = {"id": "t1", "position": [0.0, 0.0, 46.5], "orientation": [0.0, 0.0, 1.0, 0.0]}
    msg.update(over)
    return msg


BAD = [
    ("random bytes", b"\xc1\xff\x00garbage", "payload", "not a valid msgpack"),
    ("truncated msgpack", pack(valid())[:-3], "payload", "msgpack"),
    ("trailing bytes", pack(valid()) + b"\x00", "payload", "trailing"),
    ("not a map", pack([1, 2, 3]), "payload", "is not of type 'object'"),
    ("missing id", pack({"position": [0, 0, 40], "orientation": [0, 0, 1, 0]}), "payload", "'id' is a required"),
    ("bool id", pack(valid(id=True)), "id", ""),
    ("string position", pack(valid(position="0,0,40")), "position", "is not of type 'array'"),
    ("short position", pack(valid(position=[0, 0])), "position", "too short"),
    ("NaN position", pack(valid(position=[0.0, float("nan"), 40.0])), "position", "finite"),
    ("infinite quaternion", pack(valid(orientation=[0.0, 0.0, float("inf"), 0.0])), "orientation", "finite"),
    ("non-unit quaternion", pack(valid(orientation=[0.0, 0.0, 1.2, 0.0])), "orientation", "norm 1.2"),
    ("zero quaternion", pack(valid(orientation=[0.0, 0.0, 0.0, 0.0])), "orientation", "norm 0"),
    ("position and matrix", pack(valid(matrix=np.eye(4).tolist())), "payload", ""),
    ("orientation without position", pack({"id": 1, "orientation": [0, 0, 1, 0]}), "payload", ""),
    ("priority without an orientation", pack({"id": 1, "position": [0, 0, 50], "priority": "position"}), "payload", ""),
    ("unknown priority", pack(valid(priority="orientation")), "priority", "is not one of"),
    ("unknown preference", pack(valid(prefer="closest")), "prefer", "is not one of"),
    ("preference of the wrong type", pack(valid(prefer=1)), "prefer", "is not one of"),
    ("extra field", pack(valid(colour="red")), "payload", "Additional properties"),
    ("huge array", pack(valid(seed=[0.0] * 1000)), "payload", "msgpack"),
    ("huge string", pack(valid(id="x" * 5000)), "payload", "msgpack"),
    ("long id", pack(valid(id="x" * 300)), "id", ""),
    ("oversized payload", b"\x00" * 20000, "payload", "at most"),
    ("seed outside limits", pack(valid(seed=[5.0, 0.0, 0.95, 0.0, 0.0])), "seed[2]", "outside the joint limits"),
    ("seed wrong length", pack(valid(seed=[5.0, 0.0])), "seed", "expected 5 joint values"),
    ("NaN seed", pack(valid(seed=[5.0, 0.0, float("nan"), 0.0, 0.0])), "seed", "finite"),
    ("far outside workspace", pack(valid(position=[0.0, 0.0, 900.0])), "position", "outside the workspace"),
    ("negative tolerance", pack(valid(tolerance={"position_mm": -1.0})), "tolerance.position_mm", ""),
    ("matrix 3x3", pack({"id": 1, "matrix": np.eye(3).tolist()}), "matrix", "too short"),
    ("improper rotation", pack({"id": 1, "matrix": [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 1, 46.5], [0, 0, 0, 1]]}),
     "matrix", "determinant"),
    ("skewed rotation", pack({"id": 1, "matrix": [[-1, 0.01, 0, 0], [0, -1, 0, 0], [0, 0, 1, 46.5], [0, 0, 0, 1]]}),
     "matrix", "orthonormal"),
    ("bad last row", pack({"id": 1, "matrix": [[-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 1, 46.5], [0, 0, 1, 1]]}),
     "matrix[3]", "last row"),
    ("non-finite matrix", pack({"id": 1, "matrix": [[float("nan")] * 4] * 4}), "matrix", "finite"),
]


