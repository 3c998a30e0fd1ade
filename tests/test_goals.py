"""Goals below a full pose: the residual split, the wire, the service's refusal of a goal its model lacks, and
the compiled numerical peer for the position goal and position priority."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.core.goals import goal_met, limited_by, orientation_parts_deg
from service.core.kinematics import Instrument
from service.core.rotations import matrix_from_rotvec
from service.edge.wire import Workspace, decode_target, pack, pose_fields
from service.edge.wire_examples import valid
from service.solvers.gauss_newton import GaussNewtonSolver
from service.solvers.result import Tolerance
from service.tools.goals_eval import best_orientation_at_position, make_goal_targets, minimal_motion
from tests.zenoh_helpers import client, query, start_service, stop_service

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


def test_the_service_refuses_a_goal_its_model_lacks_by_name_and_reports_every_component(service):
    q = np.array([10.0, 0.3, -0.2, 0.4, 0.1])
    with client(service.port) as (session, _, _):
        ok, r = query(session, "endo/ik/left/solve", pack({"id": "pos", "position": INST.fk(q)[:3, 3].tolist()}))
        assert not ok and r["status"] == "rejected" and r["message"].startswith("orientation: a position goal")
        assert "solves pose goals only" in r["message"]
        ok, r = query(session, "endo/ik/left/solve", pack({"id": "pri", **pose_fields(INST.fk(q)),
                                                           "priority": "position"}))
        assert not ok and r["message"].startswith("priority: a pose with the position first")
        # a master pose 5° off the instrument's set about the tool's x axis: a pose goal's best effort
        off = _turned(INST.fk(q), [np.radians(5.0), 0.0, 0.0])
        ok, r = query(session, "endo/ik/left/solve", pack({"id": "off", **pose_fields(off), "seed": q.tolist()}))
        assert ok and r["status"] == "unreachable" and r["goal"] == "pose" and r["limited_by"] in ("position",
                                                                                                 "orientation")
        tip = INST.fk(np.array(r["q"]))
        assert (r["pointing_error_deg"], r["roll_error_deg"]) == pytest.approx(orientation_parts_deg(tip, off))
        ok, r = query(session, "endo/ik/left/solve", pack({"id": "on", **pose_fields(INST.fk(q))}))
        assert ok and r["status"] == "reached" and r["limited_by"] is None and r["pointing_error_deg"] < 0.01


def test_a_recording_with_every_goal_kind_checks_clean(service, capsys):
    from service.cli import main

    files = [str(p) for p in service.recordings.glob("*.mcap")]
    assert main(["replay", "--check", "--no-progress", *files]) == 0
    assert main(["replay", "--no-progress", *files]) == 0
    assert "0 changed" in capsys.readouterr().out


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


def test_eval_compares_goal_peers_and_lists_a_policy_that_does_not_serve_the_goal(tmp_path, capsys):
    from service.cli import main

    assert main(["eval", "--goal", "position", "--solvers", "policy,gn,lsq,dls", "--targets", "30", "--out",
                 str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| policy | not served: it solves pose goals only" in out and "| gn | 100.00 % |" in out
    assert "| lsq | 100.00 % |" in out and "| dls |" in out and "| dls | not served" not in out
    summary = json.loads((tmp_path / "eval_position.json").read_text())
    assert summary["solvers"]["gn"]["reference"]["median_ratio"] <= 1.1
    assert summary["solvers"]["lsq"]["reference"]["median_ratio"] <= 1.1


def test_the_client_asks_each_goal_and_shows_the_refusal(service, capsys):
    from service.cli import main

    connect = ["--connect", f"tcp/127.0.0.1:{service.port}", "--query", "--position", "0", "0", "56.5"]
    assert main(["client", *connect, "--goal", "position"]) == 1
    assert "orientation: a position goal" in capsys.readouterr().out
    assert main(["client", *connect, "--goal", "position_priority"]) == 1
    assert "priority: a pose with the position first" in capsys.readouterr().out
    assert main(["client", *connect]) == 0
    out = capsys.readouterr().out
    assert '"goal": "pose"' in out and '"pointing_error_deg"' in out
    assert main(["client", *connect, "--goal", "position", "--orientation", "0", "0", "1", "0"]) == 2
