"""Goals below a full pose: the residual split, the wire, the position policy (the position goal, position
priority) in-process and over Zenoh, the refusal of a goal no served model solves, and the compiled numerical
peer for both goals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from service.core.formulation import step_sizes
from service.core.goals import goal_met, limited_by, orientation_parts_deg
from service.core.kinematics import Instrument
from service.core.rotations import matrix_from_rotvec
from service.edge.wire import Workspace, decode_target, pack, pose_fields
from service.solvers.gauss_newton import GaussNewtonSolver
from service.solvers.onnx_policy import goal_models_for
from service.solvers.policy import PolicySolver
from service.solvers.result import Tolerance
from service.tools.goals_eval import best_orientation_at_position, make_goal_targets, minimal_motion
from tests.wire_examples import valid
from tests.zenoh_helpers import client, query, start_service, stop_service

ROOT = Path(__file__).parents[1]
INST = Instrument.default()
WORKSPACE = Workspace.of(INST)


def _turned(T: np.ndarray, rotvec_tool: np.ndarray) -> np.ndarray:
    """``T`` turned by ``rotvec_tool`` (rad) about axes of its own tool frame."""
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ matrix_from_rotvec(rotvec_tool)
    return out


def test_the_orientation_error_splits_into_pointing_and_roll_in_the_tool_frame():
    T = INST.fk(np.array([10.0, 0.3, -0.2, 0.4, 0.1]))
    assert orientation_parts_deg(T, T) == pytest.approx((0.0, 0.0), abs=1e-9)
    assert orientation_parts_deg(T, _turned(T, [0, 0, np.radians(7.0)])) == pytest.approx((0.0, 7.0), abs=1e-9)
    assert orientation_parts_deg(T, _turned(T, [np.radians(4.0), 0, 0])) == pytest.approx((4.0, 0.0), abs=1e-9)
    both = orientation_parts_deg(T, _turned(_turned(T, [0, np.radians(3.0), 0]), [0, 0, np.radians(5.0)]))
    assert both == pytest.approx((3.0, 5.0), abs=1e-9)


def test_the_distal_roll_turns_the_tool_about_its_own_axis_only():
    """Measured by the issue: q5's Jacobian column is zero in position and the tool's z in rotation."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = INST.random_q(rng)
        moved = q.copy()
        moved[4] = np.clip(q[4] + 0.2, INST.lower[4], INST.upper[4])
        pointing, roll = orientation_parts_deg(INST.fk(q), INST.fk(moved))
        assert pointing == pytest.approx(0.0, abs=1e-7) and roll == pytest.approx(np.degrees(moved[4] - q[4]))


def test_what_meets_a_goal_and_what_limits_an_answer():
    assert goal_met("pose", 0.005, 0.005, 0.01, 0.01) and not goal_met("pose", 0.005, 0.5, 0.01, 0.01)
    assert goal_met("position", 0.005, 40.0, 0.01, 0.01) and goal_met("position_priority", 0.005, 4.0, 0.01, 0.01)
    assert limited_by("pose", 0.5, 0.02, 0.01, 0.01) == "position"
    assert limited_by("pose", 0.02, 0.5, 0.01, 0.01) == "orientation"
    assert limited_by("position_priority", 0.005, 2.0, 0.01, 0.01) == "orientation"
    assert limited_by("position_priority", 0.05, 2.0, 0.01, 0.01) == "position"
    assert limited_by("position", 0.005, 90.0, 0.01, 0.01) is None


def test_the_wire_reads_a_position_goal_and_position_priority():
    position_only = {"id": "p", "position": [0.0, 0.0, 50.0]}
    assert decode_target(pack(position_only), INST, WORKSPACE).goal == "position"
    assert decode_target(pack(valid(priority="position")), INST, WORKSPACE).goal == "position_priority"
    assert decode_target(pack(valid(priority="pose")), INST, WORKSPACE).goal == "pose"
    assert decode_target(pack(valid()), INST, WORKSPACE).goal == "pose"


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    svc = start_service(tmp_path_factory.mktemp("goals"))
    yield svc
    stop_service(svc)


@pytest.fixture(scope="module")
def pose_only(tmp_path_factory):
    """The service with its pose model alone (a settings file with no goal models)."""
    tmp = tmp_path_factory.mktemp("pose_only")
    settings = tmp / "settings.json"
    settings.write_text(json.dumps({"instruments": [{"name": "left", "goal_models": []}]}))
    svc = start_service(tmp, "--settings", str(settings))
    yield svc
    stop_service(svc)


@pytest.fixture(scope="module")
def policy():
    return PolicySolver.load(None, INST)


def test_the_shipped_models_serve_every_goal_each_goal_by_its_own_model(policy):
    position_model = PolicySolver.load(goal_models_for(INST)[0], INST, goal_models=())
    assert policy.goals == ("pose", "position", "position_priority")
    assert position_model.own_goals == ("position", "position_priority")
    assert position_model.formulation.goal == "position" and policy.formulation.goal == "pose"
    assert policy.model_for("pose") == policy.model_id
    assert policy.model_for("position") == policy.model_for("position_priority") == position_model.model_id
    assert PolicySolver.load(None, INST, goal_models=()).goals == ("pose",)


def test_the_position_policy_reaches_position_goals_with_close_to_the_least_joint_motion(policy):
    """The issue's bar on random reachable positions from random starts: >= 99.9 % within 0.01 mm (here every
    one of 400), the median range-scaled motion within 1.1x the minimal-displacement optimum."""
    targets = make_goal_targets(INST, "position", 400, seed=21)
    ratios = []
    for i in range(400):
        r = policy.solve(targets.targets2base[i], targets.q_starts[i], Tolerance(0.01, 0.01), goal="position")
        assert r.status == "reached" and r.position_error_mm <= 0.01 and r.goal == "position"
        assert INST.within_limits(r.path).all()
        assert np.max(np.abs(np.diff(r.path, axis=0)) / step_sizes(policy.formulation, INST)) <= 1 + 1e-9
        if i < 30:
            opt = minimal_motion(INST, targets.targets2base[i], targets.q_starts[i],
                                 [targets.q_starts[i], targets.q_targets[i], r.q])
            ratios.append(float(np.linalg.norm((r.q - targets.q_starts[i]) / (INST.upper - INST.lower))) / opt)
    assert np.median(ratios) <= 1.1


def test_position_priority_holds_the_position_and_turns_as_close_as_the_optimum(policy):
    targets = make_goal_targets(INST, "position_priority", 300, seed=22)
    mine, best = [], []
    for i in range(300):
        r = policy.solve(targets.targets2base[i], targets.q_starts[i], Tolerance(0.01, 0.01),
                         goal="position_priority")
        assert r.status == "reached" and r.position_error_mm <= 0.01 and INST.within_limits(r.path).all()
        if i < 40:
            best.append(best_orientation_at_position(INST, targets.targets2base[i], [targets.q_targets[i], r.q]))
            mine.append(r.orientation_error_deg)
    assert np.median(mine) <= 1.02 * np.median(best)


def test_the_position_loop_fused_is_the_plain_loop_bit_for_bit():
    fused = PolicySolver.load(goal_models_for(INST)[0], INST, goal_models=())
    plain = PolicySolver.load(goal_models_for(INST)[0], INST, fused=False, goal_models=())
    for goal in ("position", "position_priority"):
        targets = make_goal_targets(INST, goal, 100, seed=23)
        for i in range(100):
            a = fused.solve(targets.targets2base[i], targets.q_starts[i], goal=goal)
            b = plain.solve(targets.targets2base[i], targets.q_starts[i], goal=goal)
            assert np.array_equal(a.path, b.path) and a.status == b.status and a.steps == b.steps
            assert (a.position_error_mm, a.orientation_error_deg) == (b.position_error_mm, b.orientation_error_deg)


def test_the_position_policy_does_not_see_the_orientation():
    """Its loop measures the position alone: two targets at one position with different orientations give it
    the same path; the result still reports the orientation error it ended with."""
    solver = PolicySolver.load(goal_models_for(INST)[0], INST, goal_models=())
    q, start = np.array([12.0, 0.2, -0.3, 0.1, 0.0]), np.array([5.0, -0.2, 0.2, -0.3, 0.4])
    a, b = INST.fk(q), _turned(INST.fk(q), [0.3, -0.2, 0.5])
    ra, rb = solver.solve(a, start, goal="position"), solver.solve(b, start, goal="position")
    assert np.array_equal(ra.path, rb.path) and ra.orientation_error_deg != rb.orientation_error_deg


def test_the_service_solves_every_goal_by_its_model_and_reports_every_component(service, policy):
    q = np.array([10.0, 0.3, -0.2, 0.4, 0.1])
    with client(service.port) as (session, _, _):
        ok, r = query(session, "endo/ik/left/solve", pack({"id": "pos", "position": INST.fk(q)[:3, 3].tolist()}))
        assert ok and r["status"] == "reached" and r["goal"] == "position" and r["commanded"]
        assert r["position_error_mm"] <= 0.01 and r["orientation_error_deg"] is None and r["pointing_error_deg"] is None
        assert r["model"] == policy.model_for("position") != policy.model_id
        # a master pose 5° off the instrument's set about the tool's x axis
        off = _turned(INST.fk(q), [np.radians(5.0), 0.0, 0.0])
        ok, r = query(session, "endo/ik/left/solve", pack({"id": "pri", **pose_fields(off), "seed": q.tolist(),
                                                           "priority": "position"}))
        assert ok and r["status"] == "reached" and r["goal"] == "position_priority" and r["commanded"]
        assert r["position_error_mm"] <= 0.01 and r["limited_by"] is None
        tip = INST.fk(np.array(r["q"]))
        assert (r["pointing_error_deg"], r["roll_error_deg"]) == pytest.approx(orientation_parts_deg(tip, off))
        best = best_orientation_at_position(INST, off, [q, np.array(r["q"])])
        assert r["orientation_error_deg"] <= 1.02 * best
        ok, r = query(session, "endo/ik/left/solve", pack({"id": "off", **pose_fields(off), "seed": q.tolist()}))
        assert ok and r["status"] == "unreachable" and r["goal"] == "pose" and not r["commanded"]
        assert r["limited_by"] in ("position", "orientation") and r["model"] == policy.model_id
        assert r["position_error_mm"] > 0.01  # the pose goal trades the position away: what priority avoids
        ok, r = query(session, "endo/ik/left/solve", pack({"id": "on", **pose_fields(INST.fk(q))}))
        assert ok and r["status"] == "reached" and r["limited_by"] is None and r["pointing_error_deg"] < 0.01


def test_a_service_without_goal_models_refuses_those_goals_by_name(pose_only):
    q = np.array([10.0, 0.3, -0.2, 0.4, 0.1])
    with client(pose_only.port) as (session, _, _):
        ok, r = query(session, "endo/ik/left/solve", pack({"id": "pos", "position": INST.fk(q)[:3, 3].tolist()}))
        assert not ok and r["status"] == "rejected" and r["message"].startswith("orientation: a position goal")
        assert "solves pose goals only" in r["message"]
        ok, r = query(session, "endo/ik/left/solve", pack({"id": "pri", **pose_fields(INST.fk(q)),
                                                           "priority": "position"}))
        assert not ok and r["message"].startswith("priority: a pose with the position first")


def test_a_recording_with_every_goal_kind_replays_identical_and_checks_clean(service, capsys):
    from service.cli import main

    files = [str(p) for p in service.recordings.glob("*.mcap")]
    assert main(["replay", "--check", "--no-progress", *files]) == 0
    assert main(["replay", "--no-progress", *files]) == 0
    out = capsys.readouterr().out
    assert "0 changed" in out


def test_gauss_newton_reaches_position_goals_with_close_to_the_least_joint_motion():
    gn = GaussNewtonSolver(INST)
    targets = make_goal_targets(INST, "position", 600, seed=11)
    within, ratios = 0, []
    for i in range(600):
        r = gn.solve(targets.targets2base[i], targets.q_starts[i], Tolerance(0.01, 0.01), goal="position")
        within += int(r.position_error_mm <= 0.01)
        assert r.status == "reached" or r.position_error_mm > 0.01
        assert INST.within_limits(r.path).all()
        if i < 40:
            opt = minimal_motion(INST, targets.targets2base[i], targets.q_starts[i],
                                 [targets.q_starts[i], targets.q_targets[i], r.q])
            mine = float(np.linalg.norm((r.q - targets.q_starts[i]) / (INST.upper - INST.lower)))
            ratios.append(mine / opt)
    assert within / 600 >= 0.999
    assert np.median(ratios) <= 1.1


def test_gauss_newton_with_position_priority_holds_the_position_and_turns_as_close_as_the_optimum():
    gn = GaussNewtonSolver(INST)
    targets = make_goal_targets(INST, "position_priority", 300, seed=12)
    within, mine, best = 0, [], []
    for i in range(300):
        r = gn.solve(targets.targets2base[i], targets.q_starts[i], Tolerance(0.01, 0.01), goal="position_priority")
        within += int(r.position_error_mm <= 0.01)
        assert INST.within_limits(r.path).all()
        if i < 40:
            opt = best_orientation_at_position(INST, targets.targets2base[i], [targets.q_targets[i], r.q])
            mine.append(r.orientation_error_deg)
            best.append(opt)
    assert within / 300 >= 0.999
    assert np.median(mine) <= 1.02 * np.median(best)


@pytest.mark.slow  # the goal evaluation of four solvers against the optimum (about 30 s)
def test_eval_compares_the_policy_with_its_goal_peers(tmp_path, capsys):
    from service.cli import main

    assert main(["eval", "--goal", "position", "--solvers", "policy,gn,lsq,dls", "--targets", "30", "--out",
                 str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| policy | 100.00 % |" in out and "| gn | 100.00 % |" in out
    assert "| lsq | 100.00 % |" in out and "| dls |" in out and "| dls | not served" not in out
    summary = json.loads((tmp_path / "eval_position.json").read_text())
    assert summary["solvers"]["policy"]["reference"]["median_ratio"] <= 1.1
    assert summary["solvers"]["gn"]["reference"]["median_ratio"] <= 1.1
    assert summary["solvers"]["lsq"]["reference"]["median_ratio"] <= 1.1


def test_the_client_asks_each_goal(service, pose_only, capsys):
    from service.cli import main

    connect = ["--connect", f"tcp/127.0.0.1:{service.port}", "--query", "--position", "0", "0", "56.5"]
    assert main(["client", *connect, "--goal", "position"]) == 0
    assert '"goal": "position"' in capsys.readouterr().out
    assert main(["client", *connect, "--goal", "position_priority"]) == 0
    assert '"goal": "position_priority"' in capsys.readouterr().out
    refused = ["--connect", f"tcp/127.0.0.1:{pose_only.port}", "--query", "--position", "0", "0", "56.5"]
    assert main(["client", *refused, "--goal", "position"]) == 1
    assert "orientation: a position goal" in capsys.readouterr().out
    assert main(["client", *connect]) == 0
    out = capsys.readouterr().out
    assert '"goal": "pose"' in out and '"pointing_error_deg"' in out
    assert main(["client", *connect, "--goal", "position", "--orientation", "0", "0", "1", "0"]) == 2


def test_the_teleoperation_example_follows_a_master_off_the_set_with_the_position_first(tmp_path, capsys):
    """scripts/teleop.py, small: every master pose's position met over Zenoh, commanded; the recording replays
    identical and checks clean (its exit code says both)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("teleop", ROOT / "scripts" / "teleop.py")
    assert spec is not None and spec.loader is not None
    teleop = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(teleop)
    assert teleop.main(["--targets", "30", "--out", str(tmp_path)]) == 0
    text = (tmp_path / "teleop.md").read_text()
    assert "| position within 0.01 mm (%) | 100 |" in text and "| commanded (%) | 100 |" in text
    assert "'changed'" not in text and "check: {'requests': 60" in text
