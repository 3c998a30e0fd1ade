"""The observation and the action step: one definition, used by the training env and the service.

Everything here is batched over a leading dimension ``N`` and pure numpy. A model file carries the
:class:`Formulation` it was trained with (ONNX metadata), and the service rebuilds it from there,
so a policy is always served with the observation and step it learned.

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

``scaled`` (16 floats, scale-invariant)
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
    ====== ================================================ =====================

``descent`` (22 floats: ``scaled``, then where the error measure falls fastest; the shipped one)
    ====== ================================================ =====================
    index  value                                            range
    ====== ================================================ =====================
    0-15   as ``scaled``
    16-20  unit direction, in action space, of steepest     [-1, 1]
           descent of ``ρ`` (:func:`relative_error`, at the
           tolerance shown): ``-∇ρ`` through the Jacobian
           (linearized error), times the step sizes, a
           joint at a limit that it would push out held
    21     log10(‖that gradient‖ / ρ) / 3: ρ's relative     ≈ [-3, 1]
           fall per unit action (0 at a stationary point)
    ====== ================================================ =====================

    Both the service's compiled loop and the numpy path take these six from one kernel,
    :func:`descent_features` (over :mod:`service.core.kernels`); a best effort is a stationary point of ``ρ``
    inside the limits, and this is the observation that says how far from one the policy is.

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
(an unreachable target's best effort); otherwise ``g = 1``. With ``cancellation_scale`` ``σ₀``, ``s`` is
also multiplied by ``min(1, σ / σ₀)``, ``σ`` the :func:`cancellation` of the descent: where the position
and the orientation error ask for opposite moves (near a best effort's optimum) the step shrinks with
what is left of their sum, so that the policy settles there instead of circling it.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal

import numpy as np

from service.core import libm
from service.core.goals import Goal
from service.core.instrument_batch import InstrumentBatch, kernel_chains
from service.core.kernels import (
    JOINT_FEATURES,
    JOINT_GLOBALS,
    NEWTON_DAMPING,
    OBS_DESCENT,
    OBS_JOINTS,
    OBS_NEWTON,
    OBS_PAPER,
    OBS_SCALED,
    P_ACTIVE,
    P_ADAPTIVE,
    P_CANCELLATION,
    P_DAMPING,
    P_GAIN,
    P_GAIN_MIN,
    P_GOAL,
    P_NORM,
    P_OBSERVATION,
    P_ON_GOAL_NUM,
    P_RESIDUAL,
    P_SCALE_DEG,
    P_SCALE_MM,
    P_STALL,
    P_STEP,
    T_REACH_DEG,
    T_REACH_MM,
    T_SCALE_DEG,
    T_SCALE_MM,
    T_SHOWN_DEG,
    T_SHOWN_MM,
    T_SHOWN_SCALE_DEG,
    T_SHOWN_SCALE_MM,
    T_SIZE,
)
from service.core.kinematics import Array, Instrument, pose_error
from service.core.loop_kernels import descent_batch, joints_observation_batch

FORMULATION_VERSION = "endo-ik-formulation/1"
ObservationKind = Literal["paper", "scaled", "descent", "newton", "joints"]
PolicyGoal = Literal["pose", "position"]  # what a policy is trained to meet (Formulation.goal)
POLICY_GOALS: tuple[PolicyGoal, ...] = ("pose", "position")
# the request goals each serves: position priority is the position policy, then the orientation at that position
SERVED_GOALS: dict[str, tuple[Goal, ...]] = {"pose": ("pose",), "position": ("position", "position_priority")}
GOAL_CODE = {"pose": 0.0, "position": 1.0}  # the kernels' P_GOAL
Kinematics = Instrument | InstrumentBatch  # one instrument, or one per row (the training environments)


def _observation_width(kind: str, dof: int) -> int:
    """``J + 8`` (paper), ``J + 11`` (scaled), ``2·J + 12`` (descent: ``scaled``, then ``J + 1`` descent features),
    ``3·J + 12`` (newton: ``descent``, then the ``J`` floats of the Newton action), ``JOINT_GLOBALS + J·JOINT_FEATURES``
    (joints: what every joint shares, then each joint's own)."""
    return {"paper": dof + 8, "scaled": dof + 11, "descent": 2 * dof + 12, "newton": 3 * dof + 12,
            "joints": JOINT_GLOBALS + dof * JOINT_FEATURES}[kind]


OBSERVATION_KINDS = ("paper", "scaled", "descent", "newton", "joints")
OBSERVATION_CODE = {"paper": OBS_PAPER, "scaled": OBS_SCALED, "descent": OBS_DESCENT,
                    "newton": OBS_NEWTON, "joints": OBS_JOINTS}  # the kernels' kind
_LOG_FLOOR = 1e-9  # below any error the float64 kinematics resolves, keeps log10 finite


@dataclass(frozen=True)
class Formulation:
    """How the policy sees the instrument and moves it. Lengths mm, angles as labelled.

    :param observation: ``paper`` (13 raw floats), ``scaled`` (16) or ``descent`` (22), see the module docstring.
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
    :param best_effort_norm: exponent ``k`` of the tolerance-relative error (:func:`relative_error`), the
        measure a best effort minimizes: 2 is the Euclidean combination of the two errors; below 2 the
        answer may trade more of one error for less of the other.
    :param best_effort_mm_per_deg: mm of position error that weigh as much as 1° of orientation error in
        that measure; ``None``: the tolerance's own ratio ``goal_size_mm / goal_rot_deg``.
    :param cancellation_scale: ``σ₀``: with it, the step is also scaled by ``min(1, σ / σ₀)``, ``σ`` the
        descent's cancellation (:func:`cancellation`): 1 where moving lowers both errors together, 0 at
        a best effort's trade-off, where the position and the orientation error pull apart. Needs the
        ``descent`` observation and ``best_effort_mm_per_deg``.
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
        (fixed for the instrument, :func:`restart_starts`), and answers with the first that reaches, or else the
        best of all, its path a bounded move from the request's start to that attempt's start, then the attempt
        (0: none). The solvers' loops only, like ``stall_steps``: a local solver's answer from a start in another
        basin of a chain with many solutions (measured in docs/results/shared_model).
    :param newton_active_set: the Newton action leaves out a joint at a limit that the error pushes outward (its
        action 0, the others solved without it): on chains whose joints often sit at a limit, the free joints
        then take a step that the clamp does not undo (the shared model's; measured in
        docs/results/structures).
    :param newton_damping: the Newton action's damping ``λ`` (mm), ``None``: ``NEWTON_DAMPING`` (1e-3, the
        shipped pose model's).
    :param goal: what the policy is trained to meet: ``pose`` (position and orientation) or ``position``
        (the position alone: the orientation error is not measured, so neither the observation, the step
        scale, the reach check nor the best-effort pick sees it; :func:`measure`). A ``position`` model
        serves the position goal and, with the orientation finish, position priority (:data:`SERVED_GOALS`).
    """

    observation: ObservationKind = "scaled"
    step_size_rad: float = 0.05
    trans_step_size_mm: float = 1.0
    adaptive_step: bool = True
    step_scale_position_mm: float = 2.0
    step_scale_orientation_deg: float = 4.0
    goal_size_mm: float = 0.01
    goal_rot_deg: float = 0.01
    on_goal_num: int = 5
    max_steps: int = 300
    gain_action: bool = False
    gain_min: float = 0.01
    best_effort_norm: float = 2.0
    best_effort_mm_per_deg: float | None = None
    cancellation_scale: float | None = None
    goal: PolicyGoal = "pose"
    command_step_rad: float | None = None
    command_trans_step_mm: float | None = None
    newton_residual: bool = False
    stall_steps: int = 0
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
        c = self.cancellation_scale
        if c is not None:
            if not (np.isfinite(c) and c > 0):
                raise ValueError(f"cancellation_scale: expected a positive finite number or null, got {c!r}")
            if self.observation not in ("descent", "newton", "joints") or w is None:
                raise ValueError("cancellation_scale: needs observation 'descent', 'newton' or 'joints' and "
                                 "best_effort_mm_per_deg")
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
        fields_ = asdict(self)
        # at their defaults, left out: a model's formulation reads as it did before they existed
        for name in ("goal", "newton_active_set", "newton_damping", "restarts"):
            if fields_[name] == getattr(Formulation, name):
                del fields_[name]
        return json.dumps({"version": FORMULATION_VERSION, **fields_}, sort_keys=True)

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
        known = {f.name for f in fields(cls)}
        unknown = set(raw) - known
        if unknown:
            raise ValueError(f"formulation: unknown fields {sorted(unknown)}")
        return cls(**raw)


def step_sizes(formulation: Formulation, instrument: Kinematics) -> Array:
    """Largest step per joint ``(J,)``: mm for the prismatic joint, rad for the others."""
    return np.array([
        formulation.trans_step_size_mm if kind == "prismatic" else formulation.step_size_rad
        for kind in instrument.joint_types
    ])


RESTART_SEED = 0  # the restarts' starts: the same for every request (a solve is a function of its request)


def restart_starts(instrument: Instrument, count: int) -> Array:
    """The starts a best effort's ``count`` restarts run from, ``(count, J)`` (``formulation.restarts``, or the
    Gauss-Newton peer's ``pose_restarts``): uniform inside the limits, drawn from ``RESTART_SEED``, the same for
    every request to the instrument."""
    return instrument.random_q(np.random.default_rng(RESTART_SEED), count)


def command_steps(formulation: Formulation, instrument: Kinematics) -> Array:
    """The largest move per joint ``(J,)`` between two commanded path points: the command bounds, else the
    policy's step sizes (:func:`step_sizes`)."""
    f = formulation
    rot = f.step_size_rad if f.command_step_rad is None else f.command_step_rad
    trans = f.trans_step_size_mm if f.command_trans_step_mm is None else f.command_trans_step_mm
    return np.array([trans if kind == "prismatic" else rot for kind in instrument.joint_types])


def path_bounds(formulation: Formulation, instrument: Kinematics) -> Array:
    """The command bounds (:func:`command_steps`) where a policy step may move a joint farther than them (its
    path then needs the points between: :func:`service.core.loop_kernels.commanded`), else an empty array."""
    bounds = command_steps(formulation, instrument)
    return bounds if np.any(bounds < step_sizes(formulation, instrument)) else np.empty(0)


def step_params(formulation: Formulation, instrument: Kinematics) -> Array:
    """The formulation's step and observation for the compiled kernels, ``(P_STEP + J,)`` float64, laid out
    by :mod:`service.core.kernels`' ``P_*`` indices (the step sizes of :func:`step_sizes` last)."""
    f = formulation
    params = np.empty(P_STEP + instrument.dof)
    params[P_SCALE_MM], params[P_SCALE_DEG] = f.step_scale_position_mm, f.step_scale_orientation_deg
    params[P_ADAPTIVE], params[P_GAIN], params[P_GAIN_MIN] = float(f.adaptive_step), float(f.gain_action), f.gain_min
    params[P_ON_GOAL_NUM], params[P_NORM] = float(f.on_goal_num), f.best_effort_norm
    params[P_CANCELLATION] = f.cancellation_scale or 0.0
    params[P_OBSERVATION] = OBSERVATION_CODE[f.observation]
    params[P_GOAL] = GOAL_CODE[f.goal]
    params[P_RESIDUAL] = float(f.newton_residual)
    params[P_STALL] = float(f.stall_steps)
    params[P_ACTIVE] = float(f.newton_active_set)
    params[P_DAMPING] = NEWTON_DAMPING if f.newton_damping is None else f.newton_damping
    params[P_STEP:] = step_sizes(f, instrument)
    return params


def tolerance_array(formulation: Formulation, position_mm: float, orientation_deg: float) -> Array:
    """One request's tolerances for the policy loops, ``(T_SIZE,)`` float64, laid out by
    :mod:`service.core.kernels`' ``T_*`` indices: the reach tolerance (mm, deg) decides when the loop
    stops and whether it reached; the policy is always shown the formulation's own (it finished training
    there); each with the scales of :func:`error_scales` (the best effort is ranked at the first)."""
    s_p, s_r = error_scales(formulation, position_mm, orientation_deg)
    o_p, o_r = error_scales(formulation, formulation.goal_size_mm, formulation.goal_rot_deg)
    tols = np.empty(T_SIZE)
    tols[T_REACH_MM], tols[T_REACH_DEG] = position_mm, orientation_deg
    tols[T_SHOWN_MM], tols[T_SHOWN_DEG] = formulation.goal_size_mm, formulation.goal_rot_deg
    tols[T_SCALE_MM], tols[T_SCALE_DEG] = s_p, s_r
    tols[T_SHOWN_SCALE_MM], tols[T_SHOWN_SCALE_DEG] = o_p, o_r
    return tols


def descent_features(instrument: Kinematics, formulation: Formulation, q: Array, error: Array, s_p: Array,
                     s_r: Array) -> Array:
    """The ``descent`` observation's last ``J + 1`` floats, then the cancellation σ, ``(N, J + 2)`` (then, for a
    ``newton`` observation, its ``J`` Newton floats: ``(N, 2·J + 2)``), for ``q``
    ``(N, J)`` and its pose error ``(N, 6)``, with the error scales ``s_p``, ``s_r`` ``(N,)`` (mm, deg;
    :func:`error_scales`)."""
    return descent_batch(np.ascontiguousarray(q, dtype=np.float64), np.ascontiguousarray(error, dtype=np.float64),
                         kernel_chains(instrument), step_params(formulation, instrument),
                         np.ascontiguousarray(s_p, dtype=np.float64), np.ascontiguousarray(s_r, dtype=np.float64))


@dataclass(frozen=True)
class Measurement:
    """The pose error of a batch of configurations, what both the observation and the step need.

    :param error: ``(N, 6)``: position error mm (3), then rotation vector rad (3), base frame.
    :param position_mm: ``(N,)`` position error norm, mm.
    :param orientation_deg: ``(N,)`` orientation error angle, degrees.
    """

    error: Array
    position_mm: Array
    orientation_deg: Array

    def on_goal(self, goal_size_mm: Array | float, goal_rot_deg: Array | float) -> np.ndarray:
        """Within both tolerances now, ``(N,)`` bool."""
        return (self.position_mm <= goal_size_mm) & (self.orientation_deg <= goal_rot_deg)


def measure(instrument: Kinematics, q: Array, target2base: Array, goal: PolicyGoal = "pose") -> Measurement:
    """Pose errors of ``q`` ``(N, J)`` against ``target2base`` ``(N, 4, 4)`` (or one ``(4, 4)`` for all), as
    the policy of ``goal`` sees them: for ``position`` the orientation rows are 0 (not measured)."""
    error = pose_error(instrument.fk_batch(q), target2base)
    if goal == "position":
        error[:, 3:] = 0.0
    return Measurement(error, np.linalg.norm(error[:, :3], axis=1), np.degrees(np.linalg.norm(error[:, 3:], axis=1)))


def observe(
    formulation: Formulation, instrument: Kinematics, q: Array, m: Measurement,
    goal_size_mm: Array | float | None = None, goal_rot_deg: Array | float | None = None,
) -> Array:
    """The policy's observation ``(N, observation_width)`` as float32 (see the module docstring).

    ``goal_size_mm``/``goal_rot_deg`` override the formulation's tolerance (the curriculum's current
    level during training, per environment); the service uses the formulation's own.
    """
    tol_p = np.broadcast_to(formulation.goal_size_mm if goal_size_mm is None else goal_size_mm, q.shape[:1])
    tol_r = np.broadcast_to(formulation.goal_rot_deg if goal_rot_deg is None else goal_rot_deg, q.shape[:1])
    on_goal = m.on_goal(tol_p, tol_r).astype(np.float64)
    if formulation.observation == "paper":
        obs = np.concatenate([q, m.error[:, :3], m.position_mm[:, None], m.error[:, 3:], on_goal[:, None]], axis=1)
        return obs.astype(np.float32)
    if formulation.observation == "joints":  # the loop's own kernel, row by row
        s_p, s_r = error_scales(formulation, tol_p, tol_r)
        n = q.shape[0]
        return joints_observation_batch(
            np.ascontiguousarray(q, dtype=np.float64), np.ascontiguousarray(m.error, dtype=np.float64),
            np.ascontiguousarray(m.position_mm, dtype=np.float64),
            np.ascontiguousarray(m.orientation_deg, dtype=np.float64), np.ascontiguousarray(on_goal > 0.5),
            np.ascontiguousarray(tol_p, dtype=np.float64), np.ascontiguousarray(tol_r, dtype=np.float64),
            kernel_chains(instrument), step_params(formulation, instrument),
            np.ascontiguousarray(np.broadcast_to(s_p, (n,)), dtype=np.float64),
            np.ascontiguousarray(np.broadcast_to(s_r, (n,)), dtype=np.float64))
    parts = [_scaled_observation(instrument, q, m, on_goal, tol_p, tol_r)]
    if formulation.observation in ("descent", "newton"):
        s_p, s_r = error_scales(formulation, tol_p, tol_r)
        features = descent_features(instrument, formulation, q, m.error, np.broadcast_to(s_p, tol_p.shape),
                                    np.broadcast_to(s_r, tol_r.shape))
        parts.append(features[:, : instrument.dof + 1])
        if formulation.observation == "newton":
            parts.append(features[:, instrument.dof + 2:])
    return np.concatenate(parts, axis=1).astype(np.float32)


def _scaled_observation(instrument: Kinematics, q: Array, m: Measurement, on_goal: Array, tol_p: Array,
                        tol_r: Array) -> Array:
    """The 16 floats of the ``scaled`` observation, float64."""
    q_unit = 2.0 * (q - instrument.lower) / (instrument.upper - instrument.lower) - 1.0
    pos_norm = np.maximum(m.position_mm, _LOG_FLOOR)
    rot_norm_rad = np.maximum(np.linalg.norm(m.error[:, 3:], axis=1), _LOG_FLOOR)
    obs = np.concatenate([
        q_unit,
        m.error[:, :3] / pos_norm[:, None],
        (libm.log10(pos_norm) / 3.0)[:, None],
        m.error[:, 3:] / rot_norm_rad[:, None],
        (libm.log10(np.maximum(m.orientation_deg, _LOG_FLOOR)) / 3.0)[:, None],
        on_goal[:, None],
        (libm.log10(tol_p) / 3.0)[:, None],
        (libm.log10(tol_r) / 3.0)[:, None],
    ], axis=1)
    return obs


def step_scale(formulation: Formulation, m: Measurement) -> Array:
    """Fraction ``s`` ``(N,)`` in ``[0, 1]`` of the full step taken at this error (1 without adaptive_step)."""
    if not formulation.adaptive_step:
        return np.ones_like(m.position_mm)
    ratio = np.maximum(m.position_mm / formulation.step_scale_position_mm,
                       m.orientation_deg / formulation.step_scale_orientation_deg)
    return np.minimum(ratio, 1.0)


def cancellation(formulation: Formulation, instrument: Kinematics, q: Array, m: Measurement) -> Array:
    """``σ = ‖∇ρ‖ / (‖∇ρ_p‖ + ‖∇ρ_r‖)`` ``(N,)`` in [0, 1], in action space at the formulation's tolerance:
    how much of what the position and the orientation error each ask for survives their sum (a joint at
    a limit that the sum would push out held). 1 where both fall together; 0 at a trade-off optimum."""
    s_p, s_r = error_scales(formulation, formulation.goal_size_mm, formulation.goal_rot_deg)
    n = q.shape[0]
    features = descent_features(instrument, formulation, q, m.error, np.full(n, float(s_p)), np.full(n, float(s_r)))
    return features[:, instrument.dof + 1]


def step(formulation: Formulation, instrument: Kinematics, q: Array, action: Array, m: Measurement) -> Array:
    """The next configuration ``(N, J)``: ``clamp(q + clip(a, -1, 1)·ε·s)``; never outside the limits.

    A non-finite action component moves nothing (it is treated as 0), so no command can become NaN.
    """
    a = np.clip(np.nan_to_num(np.asarray(action, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0), -1.0, 1.0)
    scale = step_scale(formulation, m)
    if formulation.cancellation_scale is not None:
        scale = scale * np.minimum(cancellation(formulation, instrument, q, m) / formulation.cancellation_scale, 1.0)
    if formulation.gain_action:
        scale = scale * libm.power(formulation.gain_min, 0.5 * (1.0 - a[:, -1]))
    if formulation.newton_residual:  # the policy's action corrects the Newton action (the kernel's, as observed)
        s_p, s_r = error_scales(formulation, formulation.goal_size_mm, formulation.goal_rot_deg)
        n = q.shape[0]
        newton = descent_features(instrument, formulation, q, m.error, np.full(n, float(s_p)),
                                  np.full(n, float(s_r)))[:, instrument.dof + 2:]
        a = a.copy()
        a[:, : instrument.dof] = np.clip(a[:, : instrument.dof] + newton, -1.0, 1.0)
    delta = a[:, : instrument.dof] * step_sizes(formulation, instrument) * scale[:, None]
    return instrument.clamp(q + delta)


def update_on_goal(count: np.ndarray, on_goal: np.ndarray) -> np.ndarray:
    """Consecutive steps on goal ``(N,)``: one more where on goal now, else back to 0 (the reach check)."""
    return np.where(on_goal, count + 1, 0)


def error_scales(
    formulation: Formulation, goal_size_mm: Array | float, goal_rot_deg: Array | float,
) -> tuple[Array | float, Array | float]:
    """The position (mm) and orientation (°) errors that count as 1 in :func:`relative_error`.

    The orientation scale is the tolerance's; the position scale is the tolerance's too, or with
    ``best_effort_mm_per_deg`` that many mm per degree of the orientation scale (then how a best effort
    trades the two errors is the model's, whatever tolerance a request asks for).
    """
    w = formulation.best_effort_mm_per_deg
    return (goal_size_mm if w is None else w * goal_rot_deg), goal_rot_deg


def relative_error(
    formulation: Formulation, m: Measurement, goal_size_mm: Array | float, goal_rot_deg: Array | float,
) -> Array:
    """``‖(e_p / s_p, e_r / s_r)‖_k`` ``(N,)`` with the scales of :func:`error_scales` and ``k`` the
    formulation's ``best_effort_norm`` (``k = 2``: ``hypot``); about 1 on the edge of the tolerance.

    The solver's best-effort pick and the training reward both rank configurations by it.
    """
    s_p, s_r = error_scales(formulation, goal_size_mm, goal_rot_deg)
    return norm_k(m.position_mm / s_p, m.orientation_deg / s_r, formulation.best_effort_norm)


def norm_k(x: Array, y: Array, k: float) -> Array:
    """``(|x|^k + |y|^k)^(1/k)`` for ``x, y >= 0``; ``hypot`` at ``k = 2`` (the fused loop's own formula)."""
    if k == 2.0:
        return libm.hypot(x, y)
    return libm.power(libm.power(x, k) + libm.power(y, k), 1.0 / k)
