"""The project's shared type aliases, one home for each (as SB3's ``type_aliases``): arrays, the names of joint
types, goals, observation kinds and verdicts. Each module that defines the values of one (``JOINT_TYPES``,
``GOALS``, ...) imports its alias from here."""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]  # lengths mm, angles rad, unless a name says otherwise
F32 = np.ndarray  # float32 buffers shared with onnxruntime (observations, actions)
Errors = tuple[float, float]  # a pose's position error (mm) and orientation error (deg)
JointType = Literal["prismatic", "revolute", "rolling"]
Goal = Literal["pose", "position", "position_priority"]  # what a request asks (service.core.goals)
Prefer = Literal["nearest", "smooth", "any"]  # which solution a request prefers (service.core.goals)
PolicyGoal = Literal["pose", "position"]  # what a policy is trained to meet (Formulation.goal)
ObservationKind = Literal["paper", "descent", "newton", "joints"]  # service.core.formulation
Status = Literal["reached", "unreachable", "timed_out", "failed"]  # a solver's verdict (service.solvers.result)
