"""The formulation: what the policy observes and how its action steps, as a configuration with its checks, and
how the compiled kernels take it (:func:`step_params`, :func:`tolerance_array`, by the names of
:mod:`service.core.kernels.layout`). The observation and the step themselves, in numpy, are
:mod:`service.core.policy_step`; compiled, :mod:`service.core.kernels.loop`: one definition of each, the training
env's and the service's. A model file carries the :class:`Formulation` it was trained with (ONNX metadata), and
the service rebuilds it from there, so a policy is always served with the observation and step it learned.

Four observation layouts exist, shown for the 5-joint instrument (with ``J`` joints, ``q`` takes ``J``
entries and everything after it moves along; the descent direction takes ``J``: :meth:`Formulation.observation_width`):

``paper`` (13 floats, section II.C.6, taken literally)
    ====== ================================================ =====================
    index  value                                            unit
    ====== ================================================ =====================
    0-4    q                                                mm, rad
    5-7    position error ``p_target - p_tip`` (base frame) mm
    8      its norm                                         mm
    9-11   orientation error, rotation vector (base frame)  rad
    12     on goal now (1.0 or 0.0)                         –
    ====== ================================================ =====================

``descent`` (22 floats: scale-invariant, then where the error measure falls fastest)
    ====== ================================================ =====================
    index  value                                            range
    ====== ================================================ =====================
    0-4    q mapped linearly from [lower, upper] to [-1, 1] [-1, 1]
    5-7    unit direction of the position error             [-1, 1]
    8      log10(position error / 1 mm) / 3                 ≈ [-3, 0.6]
    9-11   unit direction of the orientation error          [-1, 1]
    12     log10(orientation error / 1°) / 3                ≈ [-3, 0.8]
    13     on goal now (1.0 or 0.0)                         {0, 1}
    14     log10(goal_size / 1 mm) / 3                      current tolerance
    15     log10(goal_rot / 1°) / 3                         current tolerance
    16-20  unit direction, in action space, of steepest     [-1, 1]
           descent of ``ρ`` (:func:`~service.core.policy_step.relative_error`, at the
           tolerance shown): ``-∇ρ`` through the Jacobian
           (linearized error), times the step sizes, a
           joint at a limit that it would push out held
    21     log10(‖that gradient‖ / ρ) / 3: ρ's relative     ≈ [-3, 1]
           fall per unit action (0 at a stationary point)
    ====== ================================================ =====================

    Both the service's compiled loop and the numpy path take these six from one kernel,
    :func:`~service.core.policy_step.descent_features` (over :mod:`service.core.kernels.loop`); a best effort is a
    stationary point of ``ρ`` inside the limits, and this is the observation that says how far from one the
    policy is.

``newton`` (27 floats: ``descent``, then the Newton action; the fast preset's)
    ====== ================================================ =====================
    index  value                                            range
    ====== ================================================ =====================
    0-21   as ``descent``
    22-26  the damped Gauss-Newton step of the pose error   [-4, 4]
           (DLS's 10 mm/rad weighting; the position alone
           for a position policy) as the action that takes
           it: ``Δq / (ε·s)``, clipped to four full steps
    ====== ================================================ =====================

    A policy that copies it takes a Newton step; the same kernel computes it for both paths.

``joints`` (``12 + 14·J`` floats: one model for any chain; the shared model's)
    ====== ================================================ =====================
    index  value                                            range
    ====== ================================================ =====================
    0-2    unit direction of the position error             [-1, 1]
    3      log10(position error / 1 mm) / 3                 ≈ [-3, 0.6]
    4-6    unit direction of the orientation error          [-1, 1]
    7      log10(orientation error / 1°) / 3                ≈ [-3, 0.8]
    8      on goal now (1.0 or 0.0)                         {0, 1}
    9-10   log10 of the tolerance shown (mm, °) / 3         current tolerance
    11     as ``descent``'s last float                      ≈ [-3, 1]
    ====== ================================================ =====================

    then, for each joint ``j`` base to tip, 14 floats at ``12 + 14·j``:

    ====== ================================================ =====================
    +0     present: 1.0 (a training batch pads a shorter    {0, 1}
           chain with joints of all zeros)
    +1     q mapped linearly from [lower, upper] to [-1, 1] [-1, 1]
    +2     its component of the ``descent`` direction       [-1, 1]
    +3     its Newton action / 4                            [-1, 1]
    +4-6   its type: prismatic, rolling, revolute (one-hot) {0, 1}
    +7-9   the tip's linear motion per full action of the   mm / 10
           joint (Jacobian column × ε), base frame
    +10-12 the tip's rotation per full action, base frame   rad
    +13    its place along the chain, ``j / (J − 1)``       [0, 1]
    ====== ================================================ =====================

    Every float is of one joint or of the error, none of a joint's index: a network that reads each joint's
    block with the same weights serves any number of joints in any order (``training/shared.py``). The step
    is the residual one (``newton_residual``): the model corrects each joint's Newton action.

The step: ``q ← clamp(q + clip(a, -1, 1)·ε·s·g)`` (with ``newton_residual``, ``clip(clip(a, -1, 1) + a_N,
-1, 1)`` in place of ``clip(a, -1, 1)``: the policy corrects the Newton action it observes) with ``ε`` the
per-joint step size (``step_size_rad`` for rotational joints, ``trans_step_size_mm`` for the prismatic one)
and ``s = 1`` (paper) or,
with ``adaptive_step``, ``s = min(1, max(e_p / step_scale_position_mm, e_r / step_scale_orientation_deg))``:
the step shrinks in proportion to the remaining error and never exceeds ``ε``. ``ε`` bounds a command too,
unless ``command_step_rad`` / ``command_trans_step_mm`` are smaller: then a policy step is commanded as
interpolated moves within them (:func:`command_steps`, the fast preset's 0.5 rad steps as 0.05 rad moves).
With ``gain_action`` the action has one more component ``a_g`` and ``g = gain_min^((1 − a_g)/2)`` (from
``gain_min`` at ``a_g = −1`` to 1 at ``a_g = 1``): the policy may slow down where the error cannot shrink
(an unreachable target's best effort); otherwise ``g = 1``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np

from service.core.goals import Goal
from service.core.instrument_batch import InstrumentBatch
from service.core.kernels import layout
from service.core.kinematics import Instrument
from service.core.types import Array, ObservationKind, PolicyGoal

FORMULATION_VERSION = "endo-ik-formulation/1"
POLICY_GOALS: tuple[PolicyGoal, ...] = ("pose", "position")
# the request goals each serves: position priority is the position policy, then the orientation at that position
SERVED_GOALS: dict[str, tuple[Goal, ...]] = {"pose": ("pose",), "position": ("position", "position_priority")}
GOAL_CODE = {"pose": 0.0, "position": 1.0}  # the kernels' P_GOAL
Kinematics = Instrument | InstrumentBatch  # one instrument, or one per row (the training environments)


def _observation_width(kind: str, dof: int) -> int:
    """``J + 8`` (paper), ``2·J + 12`` (descent: ``J + 11`` of the error, then ``J + 1`` descent features),
    ``3·J + 12`` (newton: ``descent``, then the ``J`` floats of the Newton action), ``JOINT_GLOBALS + J·JOINT_FEATURES``
    (joints: what every joint shares, then each joint's own)."""
    return {"paper": dof + 8, "descent": 2 * dof + 12, "newton": 3 * dof + 12,
            "joints": layout.JOINT_GLOBALS + dof * layout.JOINT_FEATURES}[kind]


OBSERVATION_KINDS = ("paper", "descent", "newton", "joints")
OBSERVATION_CODE = {"paper": layout.OBS_PAPER, "descent": layout.OBS_DESCENT,
                    "newton": layout.OBS_NEWTON, "joints": layout.OBS_JOINTS}  # the kernels' kind


@dataclass(frozen=True)
class Formulation:
    """How the policy sees the instrument and moves it. Lengths mm, angles as labelled.

    ``Formulation()`` is the shipped pose model's (``policy.onnx``, ``training/configs/shipped.json``): the ``newton``
    observation, the residual Newton step, policy steps of 0.5 rad / 10 mm commanded as 0.05 rad / 1 mm moves, the
    stall stop; a preset or a model file names every field it changes (a file written before a field existed:
    :data:`ABSENT_MEANS`).

    :param observation: ``paper`` (13 raw floats), ``descent`` (22), ``newton`` (27) or ``joints``
        (``12 + 14·J``), widths at ``J = 5``; see the module docstring.
    :param step_size_rad: largest step of a rotational (rolling, revolute) joint per policy step, rad.
    :param trans_step_size_mm: largest step of the prismatic joint per policy step, mm.
    :param adaptive_step: scale the step down in proportion to the remaining error.
    :param step_scale_position_mm: position error at and above which the full step is taken.
    :param step_scale_orientation_deg: orientation error at and above which the full step is taken.
    :param goal_size_mm: position tolerance (the paper's Goal_Size).
    :param goal_rot_deg: orientation tolerance (the paper's Goal_Rot).
    :param on_goal_num: consecutive steps on goal that count as reached (On_Goal_Num).
    :param max_steps: step budget of one solve (Max_Steps_Agent).
    :param gain_action: one more action component scales the whole step down to ``gain_min``.
    :param gain_min: the smallest step multiplier the gain action can choose.
    :param best_effort_norm: exponent ``k`` of the tolerance-relative error
        (:func:`~service.core.policy_step.relative_error`), the
        measure a best effort minimizes: 2 is the Euclidean combination of the two errors; below 2 the
        answer may trade more of one error for less of the other.
    :param best_effort_mm_per_deg: mm of position error that weigh as much as 1° of orientation error in
        that measure; ``None``: the tolerance's own ratio ``goal_size_mm / goal_rot_deg``.
    :param command_step_rad: the largest move of a rotational joint between two commanded path points, rad:
        a policy step larger than it is commanded as that many interpolated points (:func:`command_steps`);
        ``None``: the policy step (``step_size_rad``) is the bound.
    :param command_trans_step_mm: the same for the prismatic joint, mm (``None``: ``trans_step_size_mm``).
    :param newton_residual: the step takes ``clip(a + a_N, -1, 1)``, ``a_N`` the Newton action the ``newton``
        observation shows: a zero action is a bounded Gauss-Newton step, and the policy learns a correction.
    :param stall_steps: a solve whose best has not improved for this many policy steps stops there with that
        best effort (0: it runs to ``max_steps``). The solvers' loops only: a training episode runs to
        ``max_steps`` (what the policy learns is unchanged; the stop saves the steps of a best effort that
        would not have improved).
    :param restarts: a pose solve that ends as a best effort runs the loop again from up to this many other starts
        (fixed for the instrument, :func:`~service.solvers.restarts.restart_starts`), and answers with the first that
        reaches, or else the
        best of all, its path a bounded move from the request's start to that attempt's start, then the attempt
        (0: none). The solvers' loops only, like ``stall_steps``: a local solver's answer from a start in another
        basin of a chain with many solutions (measured in experiments/results/shared_model).
    :param newton_active_set: the Newton action leaves out a joint at a limit that the error pushes outward (its
        action 0, the others solved without it): on chains whose joints often sit at a limit, the free joints
        then take a step that the clamp does not undo (the shared model's; measured in
        experiments/results/structures).
    :param newton_damping: the Newton action's damping ``λ`` (mm), ``None``: ``NEWTON_DAMPING`` (1e-3, the
        shipped pose model's).
    :param goal: what the policy is trained to meet: ``pose`` (position and orientation) or ``position``
        (the position alone: the orientation error is not measured, so neither the observation, the step
        scale, the reach check nor the best-effort pick sees it; :func:`~service.core.policy_step.measure`). A
        ``position`` model
        serves the position goal and, with the orientation finish, position priority (:data:`SERVED_GOALS`).
    """

    observation: ObservationKind = "newton"
    step_size_rad: float = 0.5
    trans_step_size_mm: float = 10.0
    adaptive_step: bool = True
    step_scale_position_mm: float = 5.0
    step_scale_orientation_deg: float = 10.0
    goal_size_mm: float = 0.002
    goal_rot_deg: float = 0.01
    on_goal_num: int = 1
    max_steps: int = 300
    gain_action: bool = False
    gain_min: float = 0.01
    best_effort_norm: float = 1.5
    best_effort_mm_per_deg: float | None = 0.2
    goal: PolicyGoal = "pose"
    command_step_rad: float | None = 0.05
    command_trans_step_mm: float | None = 1.0
    newton_residual: bool = True
    stall_steps: int = 10
    newton_active_set: bool = False
    newton_damping: float | None = None
    restarts: int = 0

    def __post_init__(self) -> None:
        if self.goal not in POLICY_GOALS:
            raise ValueError(f"goal: expected one of {POLICY_GOALS}, got {self.goal!r}")
        if self.observation not in OBSERVATION_KINDS:
            raise ValueError(f"observation: expected one of {OBSERVATION_KINDS}, got {self.observation!r}")
        for name in ("step_size_rad", "trans_step_size_mm", "step_scale_position_mm", "step_scale_orientation_deg",
                     "goal_size_mm", "goal_rot_deg"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and np.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive finite number, got {value!r}")
        if self.on_goal_num < 1 or self.max_steps < 1:
            raise ValueError(f"on_goal_num and max_steps: expected >= 1, got {self.on_goal_num}, {self.max_steps}")
        if not (isinstance(self.stall_steps, int) and self.stall_steps >= 0):
            raise ValueError(f"stall_steps: expected an integer >= 0 (0: off), got {self.stall_steps!r}")
        if not (isinstance(self.restarts, int) and self.restarts >= 0):
            raise ValueError(f"restarts: expected an integer >= 0 (0: none), got {self.restarts!r}")
        if not (np.isfinite(self.best_effort_norm) and self.best_effort_norm >= 1.0):
            raise ValueError(f"best_effort_norm: expected a finite number >= 1, got {self.best_effort_norm!r}")
        w = self.best_effort_mm_per_deg
        if w is not None and not (np.isfinite(w) and w > 0):
            raise ValueError(f"best_effort_mm_per_deg: expected a positive finite number or null, got {w!r}")
        if self.newton_residual and self.observation not in ("newton", "joints"):
            raise ValueError("newton_residual: needs observation 'newton' or 'joints'")
        if self.observation == "joints" and (self.gain_action or not self.newton_residual):
            raise ValueError("observation 'joints': one action per joint, a correction to the Newton action "
                             "(newton_residual true, gain_action false)")
        d = self.newton_damping
        if d is not None and not (isinstance(d, int | float) and np.isfinite(d) and d > 0):
            raise ValueError(f"newton_damping: expected a positive finite number or null, got {d!r}")
        for name in ("command_step_rad", "command_trans_step_mm"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive finite number or null, got {value!r}")

    def observation_width(self, instrument: Instrument) -> int:
        """The observation's width for ``instrument``'s ``J`` joints (13, 16, 22 at ``J = 5``)."""
        return _observation_width(self.observation, instrument.dof)

    def action_size(self, instrument: Instrument) -> int:
        """One component per joint, and the gain when ``gain_action``."""
        return instrument.dof + int(self.gain_action)

    def with_tolerance(self, goal_size_mm: float, goal_rot_deg: float) -> Formulation:
        return replace(self, goal_size_mm=goal_size_mm, goal_rot_deg=goal_rot_deg)

    def to_json(self) -> str:
        """Every field, named: what a model file or a recording says of its formulation does not depend on
        this module's defaults (:data:`ABSENT_MEANS` reads those written before)."""
        return json.dumps({"version": FORMULATION_VERSION, **asdict(self)}, sort_keys=True)

    @property
    def goals(self) -> tuple[Goal, ...]:
        """The request goals a model of this formulation serves (:mod:`service.core.goals`)."""
        return SERVED_GOALS[self.goal]

    @classmethod
    def from_json(cls, text: str) -> Formulation:
        raw: dict[str, Any] = json.loads(text)
        version = raw.pop("version", None)
        if version != FORMULATION_VERSION:
            raise ValueError(f"formulation version: expected {FORMULATION_VERSION!r}, got {version!r}")
        if "observation" not in raw:
            raise ValueError("formulation: no observation (every version names it)")
        written = as_written(raw)
        unknown = set(written) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"formulation: unknown fields {sorted(unknown)}")
        return cls(**written)


def as_written(raw: dict[str, Any]) -> dict[str, Any]:
    """A formulation's fields as a model file, recording or recorded train config wrote them, read as they meant
    then: a field it lacks at :data:`ABSENT_MEANS`, a retired one (:data:`RETIRED`) dropped at its "off" value.

    :raises ValueError: for a retired field at any other value (this version cannot serve it).
    """
    written = {**ABSENT_MEANS, **raw}
    for name, off in RETIRED.items():  # written by earlier versions, at the value that changes nothing
        if name in written and written.pop(name) != off:
            raise ValueError(f"formulation: {name} is retired (no shipped model used it); this version serves "
                             f"it only at {off!r}: retrain with this version")
    return written


# What a field missing from a written formulation meant: a model file or recording written before the field
# existed, or (``goal``, ``newton_active_set``, ``newton_damping``, ``restarts``) by a writer that left fields at
# the then defaults out. The defaults of the dataclass are the shipped formulation (``policy.onnx``'s); these are
# the values a file written under the earlier defaults (the paper's step, no residual) relied on. Every file names
# its observation (the first version wrote it), so a formulation without one is refused.
ABSENT_MEANS: dict[str, Any] = {
    "step_size_rad": 0.05, "trans_step_size_mm": 1.0, "adaptive_step": True,
    "step_scale_position_mm": 2.0, "step_scale_orientation_deg": 4.0, "goal_size_mm": 0.01, "goal_rot_deg": 0.01,
    "on_goal_num": 5, "max_steps": 300, "gain_action": False, "gain_min": 0.01, "best_effort_norm": 2.0,
    "best_effort_mm_per_deg": None, "goal": "pose", "command_step_rad": None,
    "command_trans_step_mm": None, "newton_residual": False, "stall_steps": 0, "newton_active_set": False,
    "newton_damping": None, "restarts": 0,
}


# Fields earlier versions wrote that no shipped model used, each with the value that meant "off": a file that has it
# at that value reads as before; at another it is refused (``cancellation_scale``: a step shrunk where the position
# and orientation errors pull apart: trained, it measured worse in position, docs/model_card.md, ship_q).
RETIRED: dict[str, Any] = {"cancellation_scale": None}


def step_sizes(formulation: Formulation, instrument: Kinematics) -> Array:
    """Largest step per joint ``(J,)``: mm for the prismatic joint, rad for the others."""
    return np.array([
        formulation.trans_step_size_mm if kind == "prismatic" else formulation.step_size_rad
        for kind in instrument.joint_types
    ])


def command_steps(formulation: Formulation, instrument: Kinematics) -> Array:
    """The largest move per joint ``(J,)`` between two commanded path points: the command bounds, else the
    policy's step sizes (:func:`step_sizes`)."""
    f = formulation
    rot = f.step_size_rad if f.command_step_rad is None else f.command_step_rad
    trans = f.trans_step_size_mm if f.command_trans_step_mm is None else f.command_trans_step_mm
    return np.array([trans if kind == "prismatic" else rot for kind in instrument.joint_types])


def path_bounds(formulation: Formulation, instrument: Kinematics) -> Array:
    """The command bounds (:func:`command_steps`) where a policy step may move a joint farther than them (its
    path then needs the points between: :func:`service.core.kernels.loop.commanded`), else an empty array."""
    bounds = command_steps(formulation, instrument)
    return bounds if np.any(bounds < step_sizes(formulation, instrument)) else np.empty(0)


def step_params(formulation: Formulation, instrument: Kinematics) -> Array:
    """The formulation's step and observation for the compiled kernels, ``(P_STEP + J,)`` float64, laid out
    by :mod:`service.core.kernels.layout`' ``P_*`` indices (the step sizes of :func:`step_sizes` last)."""
    f = formulation
    params = np.empty(layout.P_STEP + instrument.dof)
    params[layout.P_SCALE_MM], params[layout.P_SCALE_DEG] = f.step_scale_position_mm, f.step_scale_orientation_deg
    params[layout.P_ADAPTIVE], params[layout.P_GAIN] = float(f.adaptive_step), float(f.gain_action)
    params[layout.P_GAIN_MIN] = f.gain_min
    params[layout.P_ON_GOAL_NUM], params[layout.P_NORM] = float(f.on_goal_num), f.best_effort_norm
    params[layout.P_OBSERVATION] = OBSERVATION_CODE[f.observation]
    params[layout.P_GOAL] = GOAL_CODE[f.goal]
    params[layout.P_RESIDUAL] = float(f.newton_residual)
    params[layout.P_STALL] = float(f.stall_steps)
    params[layout.P_ACTIVE] = float(f.newton_active_set)
    params[layout.P_DAMPING] = layout.NEWTON_DAMPING if f.newton_damping is None else f.newton_damping
    params[layout.P_STEP:] = step_sizes(f, instrument)
    return params


def tolerance_array(formulation: Formulation, position_mm: float, orientation_deg: float) -> Array:
    """One request's tolerances for the policy loops, ``(T_SIZE,)`` float64, laid out by
    :mod:`service.core.kernels.layout`' ``T_*`` indices: the reach tolerance (mm, deg) decides when the loop
    stops and whether it reached; the policy is always shown the formulation's own (it finished training
    there); each with the scales of :func:`error_scales` (the best effort is ranked at the first)."""
    s_p, s_r = error_scales(formulation, position_mm, orientation_deg)
    o_p, o_r = error_scales(formulation, formulation.goal_size_mm, formulation.goal_rot_deg)
    tols = np.empty(layout.T_SIZE)
    tols[layout.T_REACH_MM], tols[layout.T_REACH_DEG] = position_mm, orientation_deg
    tols[layout.T_SHOWN_MM], tols[layout.T_SHOWN_DEG] = formulation.goal_size_mm, formulation.goal_rot_deg
    tols[layout.T_SCALE_MM], tols[layout.T_SCALE_DEG] = s_p, s_r
    tols[layout.T_SHOWN_SCALE_MM], tols[layout.T_SHOWN_SCALE_DEG] = o_p, o_r
    return tols


def error_scales(
    formulation: Formulation, goal_size_mm: Array | float, goal_rot_deg: Array | float,
) -> tuple[Array | float, Array | float]:
    """The position (mm) and orientation (°) errors that count as 1 in :func:`~service.core.policy_step.relative_error`.

    The orientation scale is the tolerance's; the position scale is the tolerance's too, or with
    ``best_effort_mm_per_deg`` that many mm per degree of the orientation scale (then how a best effort
    trades the two errors is the model's, whatever tolerance a request asks for).
    """
    w = formulation.best_effort_mm_per_deg
    return (goal_size_mm if w is None else w * goal_rot_deg), goal_rot_deg
