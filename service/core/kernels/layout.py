"""The compiled kernels' data layouts, the one definition of each: the instrument as a chain array (``C_*`` rows,
:func:`chain_array`), a formulation's step parameters (``P_*``, packed by
:func:`service.core.formulation.step_params`), one request's tolerances (``T_*``,
:func:`service.core.formulation.tolerance_array`), the per-solve state (``S_*``), the observation kinds (``OBS_*``)
and the constants of the Newton action and the joints observation. The kernels of this folder read them by these
names; the numpy path (:mod:`service.core.formulation`) packs them by the same names. One stacked array per kind is
also the cheapest way through numba's dispatcher (experiments/results/design_measurements.md).
"""

from __future__ import annotations

import numpy as np

from service.core.kinematics import Instrument
from service.core.types import Array

# Rows of the chain array (chain_array), one column per joint, base to tip. Lengths mm, angles rad.
C_CONSTANT = 0  # rows 0-15: the joint's constant part Rx(α)·Tx(a), entry (r, c) at row C_CONSTANT + 4·r + c
C_THETA = 16  # θ, the fixed part of the joint angle
C_D = 17  # d, the link offset along z
C_TWO_R = 18  # 2·rolling radius (0 for other joints)
C_THETA_OFF = 19  # θ_off of a rolling joint (0 for other joints)
C_PRISMATIC = 20  # 1.0 for the prismatic joint, else 0.0
C_LOWER = 21  # lower joint limit (mm or rad)
C_UPPER = 22  # upper joint limit
C_TOOL = 23  # the tool length along the last z, mm, the same in every column
C_ROWS = 24

# The observation kinds (service.core.formulation's module docstring has their layouts).
OBS_PAPER, OBS_DESCENT, OBS_NEWTON, OBS_JOINTS = 0, 1, 2, 3
# The joints observation (formulation's module docstring): JOINT_GLOBALS floats shared by every joint, then
# JOINT_FEATURES per joint; its Jacobian columns in units of JOINT_LEVER_MM per full action (the lever's part).
JOINT_GLOBALS, JOINT_FEATURES = 12, 14
JOINT_LEVER_MM = 10.0
# The newton observation's Gauss-Newton step (formulation's module docstring): DLS's weighting, a small damping,
# and the action it asks for clipped to this many full steps.
NEWTON_MM_PER_RAD = 10.0
NEWTON_DAMPING = 1e-3
NEWTON_CLIP = 4.0

# The step parameters (formulation.step_params): P_STEP + J entries, the formulation's step and observation.
P_SCALE_MM = 0  # step_scale_position_mm
P_SCALE_DEG = 1  # step_scale_orientation_deg
P_ADAPTIVE = 2  # adaptive_step, 1.0 or 0.0
P_GAIN = 3  # gain_action, 1.0 or 0.0
P_GAIN_MIN = 4  # gain_min
P_ON_GOAL_NUM = 5  # on_goal_num
P_NORM = 6  # best_effort_norm k of the relative error
P_OBSERVATION = 7  # the observation kind, OBS_*
P_GOAL = 8  # formulation.goal: 0.0 pose, 1.0 position (the orientation rows of the error not measured)
P_RESIDUAL = 9  # newton_residual, 1.0 or 0.0: the Newton action is added to the policy's
P_STALL = 10  # stall_steps: a solve stops when its best is this many steps old (0.0: off)
P_ACTIVE = 11  # newton_active_set, 1.0 or 0.0: a joint at a limit that the error pushes outward: out of the Newton step
P_DAMPING = 12  # the Newton step's damping λ (newton_damping, else NEWTON_DAMPING)
P_STEP = 13  # P_STEP + j: joint j's largest step (mm or rad), formulation.step_sizes

# The tolerances of one request (formulation.tolerance_array), T_SIZE floats.
T_REACH_MM = 0  # the reach tolerance: when the loop stops and whether the result is reached
T_REACH_DEG = 1
T_SHOWN_MM = 2  # the tolerance shown to the policy (the formulation's own) and its on-goal flag
T_SHOWN_DEG = 3
T_SCALE_MM = 4  # the relative error's scales (formulation.error_scales) at the reach tolerance:
T_SCALE_DEG = 5  # the best-effort pick ranks by them
T_SHOWN_SCALE_MM = 6  # the scales at the shown tolerance: the descent observation
T_SHOWN_SCALE_DEG = 7
T_SIZE = 8

# The per-solve state vector, S_SIZE floats (written by start and advance).
S_COUNT = 0  # consecutive steps on goal
S_BEST_RHO = 1  # the lowest relative error of the path so far
S_BEST_INDEX = 2  # its step
S_POS = 3  # position error now, mm
S_ROT = 4  # orientation error now, deg
S_REACHED = 5  # 1.0 once reached
S_BEST_POS = 6  # errors of the best step, mm
S_BEST_ROT = 7  # deg
S_START_POS = 8  # errors of the start, mm
S_START_ROT = 9  # deg
S_NEWTON = 10  # S_NEWTON + j: the Newton action at the current configuration (newton observation), up to 8 joints
S_SIZE = 18


def chain_array(instrument: Instrument) -> Array:
    """The instrument for the kernels: ``(C_ROWS, J)`` float64, rows ``C_*`` (the numbers :class:`Instrument`
    computes with, copied)."""
    c = instrument.chain
    dof = instrument.dof
    out = np.zeros((C_ROWS, dof))
    out[C_CONSTANT:C_CONSTANT + 16] = c.constant.reshape(dof, 16).T
    out[C_THETA], out[C_D], out[C_TWO_R], out[C_THETA_OFF] = c.theta, c.d, c.two_r, c.theta_off
    out[C_PRISMATIC] = c.prismatic.astype(np.float64)
    out[C_LOWER], out[C_UPPER] = instrument.lower, instrument.upper
    out[C_TOOL] = instrument.description.tool_length
    return out
