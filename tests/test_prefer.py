"""Which solution (``prefer``): the null-space finish at the preference's optimum on a redundant chain, nothing
changed where the goal leaves no freedom, served, recorded and replayed over Zenoh, and a teleoperation stream with
``nearest`` that never jumps."""

from __future__ import annotations

import itertools
import json
import time
from pathlib import Path

import numpy as np
import pytest

from service.core.goals import limit_margin, margin_bounds, margin_cost, preference_cost, preference_terms
from service.core.kinematics import Instrument
from service.core.structure import bending_joints
from service.edge.wire import pack, pose_fields
from service.solvers.gauss_newton import GaussNewtonSolver
from service.solvers.policy import PolicySolver
from service.solvers.result import Tolerance
from service.tools.bench import bench_prefer
from service.tools.prefer_eval import evaluate_prefer, make_targets, prefer_table
from service.tools.replay import ReplaySolvers, ReplayTolerance, replay
from service.tools.stream import smooth_path
from tests.zenoh_helpers import client, query, start_service, stop_service
from training.structures import random_structure

TOL = Tolerance(0.01, 0.01)
# nearest finishes from the start's own least-motion steps (continuous along a stream), not from the solver's
# answer; its cost then stops within a part in a thousand of the answer's where the answer's was already the least
FROM_START = 1.001
HELD_OUT_8 = Path("tests/data/held_out_8.json")  # an 8-joint chain on which a stream finished from the answer jumped


@pytest.fixture(scope="module")
def seven() -> Instrument:
    """A held-out 7-joint chain (a pose leaves one degree of freedom), served by the shared model."""
    return Instrument(random_structure(np.random.default_rng(1007), 7, name="held-out-7"))


@pytest.mark.parametrize("prefer", ["nearest", "smooth"])
def test_the_preference_reaches_its_optimum_on_a_redundant_chain(seven, prefer):
    """Against SLSQP's optimum of the preference's cost (the pose met, inside the limits): the answers with the
    preference within 5 % of it (nearest pays a little for the limit margin), every target reached inside the
    limits; without it, farther at p90."""
    summary = evaluate_prefer([PolicySolver.load(None, seven)], prefer, n=12, seed=3, reference_n=3)
    mine, chance = summary["solvers"]["policy"][prefer], summary["solvers"]["policy"]["any"]
    assert mine["reached"] == 1.0 and mine["outside_limits"] == 0 and mine["compared"] == 3
    assert mine["ratio_median"] <= (1.01 if prefer == "smooth" else 1.05), mine
    assert chance["ratio_p90"] > mine["ratio_p90"], (mine, chance)


def test_each_solver_lowers_the_cost_within_the_tolerance_and_a_chain_without_freedom_is_unchanged(seven):
    targets, _, starts = make_targets(seven, 6, seed=5)
    bends = bending_joints(seven)
    for solver in (PolicySolver.load(None, seven), GaussNewtonSolver(seven)):
        for i in range(6):
            free = solver.solve(targets[i], starts[i], TOL, prefer="any")
            if free.status != "reached":  # a miss (Gauss-Newton has no restarts): nothing to choose among
                continue
            for prefer in ("nearest", "smooth"):
                r = solver.solve(targets[i], starts[i], TOL, prefer=prefer)
                ref, w = preference_terms(prefer, starts[i], seven.lower, seven.upper, bends)
                soft = limit_margin(starts[i], seven.lower, seven.upper)
                assert r.status == "reached" and "prefer_iterations" in r.info, (solver.name, prefer, i)
                assert r.position_error_mm <= 0.01 and r.orientation_error_deg <= 0.01
                assert seven.within_limits(r.path).all() and np.isfinite(r.path).all()
                assert preference_cost(r.q, ref, w) + margin_cost(r.q, soft) <= \
                    (preference_cost(free.q, ref, w) + margin_cost(free.q, soft)) * FROM_START + 1e-12
            assert "prefer_iterations" not in free.info
    table = Instrument.default()  # five joints: a pose leaves nothing to choose
    policy = PolicySolver.load(None, table)
    targets, _, starts = make_targets(table, 5, seed=6)
    for i in range(5):
        a, b = policy.solve(targets[i], starts[i], TOL, prefer="any"), policy.solve(targets[i], starts[i], TOL,
                                                                                  prefer="smooth")
        np.testing.assert_array_equal(a.path, b.path)
        assert "prefer_iterations" not in b.info


def test_the_margin_and_terms_made_once_per_instrument_are_the_same_as_made_per_request(seven):
    """The finish makes the limit margin's bounds and the inverse ranges once per instrument; each request's
    terms are then bit for bit those made from nothing, and no request changes what the next one starts from."""
    lower, upper = seven.lower, seven.upper
    bounds, inverse = margin_bounds(lower, upper), 1.0 / (upper - lower)
    kept = bounds.copy()
    rng = np.random.default_rng(3)
    # starts inside, deep in a margin (the ratchet), at a limit
    for q in [*seven.random_q(rng, 20), seven.clamp(lower + 0.01 * (upper - lower)), upper.copy()]:
        assert np.array_equal(limit_margin(q, lower, upper, bounds), limit_margin(q, lower, upper))
        for prefer in ("nearest", "smooth"):
            made_once = preference_terms(prefer, q, lower, upper, bending_joints(seven), inverse)
            for a, b in zip(made_once, preference_terms(prefer, q, lower, upper, bending_joints(seven)), strict=True):
                assert np.array_equal(a, b)
    assert np.array_equal(bounds, kept) and np.array_equal(inverse, 1.0 / (upper - lower))


def test_a_stream_with_nearest_follows_the_path_and_a_held_target_does_not_move_it():
    """A 1 kHz smooth path on a held-out 8-joint chain, each target solved from the last answer with ``nearest``:
    every target reached inside the limits, no joint's move between two answers over 5× the path's own largest step
    there (finished from the solver's answer instead, this stretch moved a joint 51× the step), each answer said to
    come from the start; the same target again from its answer leaves the instrument where it is."""
    inst = Instrument.from_file(HELD_OUT_8)
    solver = PolicySolver.load(None, inst)
    path = smooth_path(inst, 300, 1000.0, seed=2001)
    targets, scale = inst.fk(path), inst.upper - inst.lower
    q = path[0].copy()
    for k in range(1, len(path)):
        r = solver.solve(targets[k], q, TOL, prefer="nearest")
        assert r.status == "reached" and r.info["prefer_from_start"] == 1.0, (k, r.status, r.info)
        assert inst.within_limits(r.path).all()
        jump, step = np.max(np.abs(r.q - q) / scale), np.max(np.abs(path[k] - path[k - 1]) / scale)
        assert jump <= 5.0 * step, (k, jump / step)
        q = np.array(r.q)
    again = solver.solve(targets[-1], q, TOL, prefer="nearest")
    assert again.status == "reached"
    np.testing.assert_array_equal(again.q, q)


# On HELD_OUT_8 near a singularity (its Jacobian's least singular value a 1/17,000 of its largest): a stream's answer
# there (experiments/prefer_eval.py, seed 2001, sample 1,318) and the path's next two points. A finish by the cost's
# Gauss-Newton steps alone crept 0.2 % of the cost per iteration and stopped at its cap wherever it had got to,
# spending the tolerance's slack; the next answer moved a joint 7.4 times the path's own step.
NEAR_SINGULAR_START = [31.949992014255397, 0.4873023629074335, -0.21317130161669834, 0.0005110108252975646,
                       -0.452331671612268, -0.8047789564017863, 0.36691715808872644, 0.20021899955139888]
NEAR_SINGULAR_TARGET_Q = [21.045271376615826, -0.2997305097358217, -0.012735035403407424, 0.0011042615776386544,
                          0.4423075153516578, -0.3183558392139999, -0.4294237114558952, 0.20004003497792397]


def test_nearest_near_a_singularity_stops_at_the_least_motion_on_the_goal_itself():
    """The finish's Newton steps (the goal's curvature in its Hessian) reach the least cost (motion and limit margin)
    among the configurations that meet the pose itself, as SLSQP finds it (the pose within 1e-6 mm and 1e-6 rad),
    in a few iterations, far below the cap; not a point anywhere in the tolerance where the iterations ran out."""
    from scipy.optimize import minimize

    from service.core.kernels import kinematics as kin
    from service.core.kernels.goals import PREFER_ITERATIONS
    from service.core.kernels.layout import chain_array

    inst = Instrument.from_file(HELD_OUT_8)
    start, target = np.array(NEAR_SINGULAR_START), inst.fk(np.array(NEAR_SINGULAR_TARGET_Q))
    r = PolicySolver.load(None, inst).solve(target, start, TOL, prefer="nearest")
    assert r.status == "reached" and r.info["prefer_from_start"] == 1.0, r.info
    assert r.info["prefer_iterations"] <= 10 < PREFER_ITERATIONS, r.info
    ref, w = preference_terms("nearest", start, inst.lower, inst.upper, bending_joints(inst))
    soft = limit_margin(start, inst.lower, inst.upper)

    def cost(q: np.ndarray) -> float:
        return preference_cost(q, ref, w) + margin_cost(q, soft)

    error = kin.pose_error_at(chain_array(inst), target)
    best = minimize(cost, r.q, constraints=[{"type": "eq", "fun": error}], method="SLSQP",
                    bounds=list(zip(inst.lower, inst.upper, strict=True)), options={"maxiter": 500, "ftol": 1e-16})
    assert np.max(np.abs(error(best.x))) <= 1e-6, best
    assert np.sqrt(cost(r.q) / cost(best.x)) == pytest.approx(1.0, abs=0.01), (cost(r.q), cost(best.x))


def test_a_preference_is_served_named_in_the_result_recorded_and_replayed(seven, tmp_path):
    """Over Zenoh, one service, the 7-joint chain and Table I: ``prefer`` applied where the goal leaves freedom and
    said so, the instrument's default (``nearest``) when a request names none, ``any`` as chance gives; Table I's
    pose says it applied nothing; a bad ``prefer`` is refused by name; a teleoperation stream with the default never
    jumps more than 5× the path's own step; the recording replays identically and checks clean."""
    path = tmp_path / "seven.json"
    path.write_text(json.dumps(seven.description.to_dict()))
    settings = tmp_path / "settings.json"
    settings.write_text(json.dumps({"instruments": [{"name": "arm", "description": str(path)}, {"name": "table"}]}))
    targets, _, starts = make_targets(seven, 3, seed=8)
    bends = bending_joints(seven)
    stream = smooth_path(seven, 200, 100.0, seed=4)
    svc = start_service(tmp_path, "--settings", str(settings), instrument="arm", timeout_s=240.0)
    try:
        with client(svc.port, instrument="arm") as (session, _joints, results):
            for i in range(3):
                base = {**pose_fields(targets[i]), "seed": starts[i].tolist()}
                answers = {}
                for prefer in ("smooth", None, "any"):
                    ok, r = query(session, "endo/ik/arm/solve", pack({"id": f"{prefer}-{i}", **base}
                                                                     | ({"prefer": prefer} if prefer else {})))
                    assert ok and r["status"] == "reached", r
                    answers[prefer] = r
                assert answers["smooth"]["prefer"] == "smooth" and answers["smooth"]["prefer_applied"] is True
                assert answers[None]["prefer"] == "nearest" and answers[None]["prefer_applied"] is True
                assert answers["any"]["prefer"] == "any" and answers["any"]["prefer_applied"] is False
                for prefer, asked in (("smooth", "smooth"), ("nearest", None)):
                    ref, w = preference_terms(prefer, starts[i], seven.lower, seven.upper, bends)
                    soft = limit_margin(starts[i], seven.lower, seven.upper)
                    mine, chance = np.array(answers[asked]["q"]), np.array(answers["any"]["q"])
                    assert preference_cost(mine, ref, w) + margin_cost(mine, soft) <= \
                        (preference_cost(chance, ref, w) + margin_cost(chance, soft)) * FROM_START + 1e-12
            ok, r = query(session, "endo/ik/arm/solve", pack({"id": "bad", **pose_fields(targets[0]),
                                                              "prefer": "closest"}))
            assert not ok and r["status"] == "rejected" and r["message"].startswith("prefer:"), r
            table = Instrument.default()
            ok, r = query(session, "endo/ik/table/solve", pack({"id": "table", **pose_fields(table.fk(
                (table.lower + table.upper) / 2)), "prefer": "nearest"}))
            assert ok and r["status"] == "reached" and r["prefer"] == "nearest" and r["prefer_applied"] is False, r
            first = 1000
            for k, q in enumerate(stream):
                session.put("endo/ik/arm/target", pack({"id": first + k, **pose_fields(seven.fk(q))}))
                time.sleep(0.01)
            got = results.wait_for(lambda m: any(x.get("id") == first + len(stream) - 1 for x in m), timeout=60.0)
    finally:
        stop_service(svc)
    streamed = [x for x in got if isinstance(x.get("id"), int) and x["id"] >= first]
    assert all(x["prefer"] == "nearest" and x["prefer_applied"] for x in streamed if x["status"] == "reached")
    answered = sorted((x["id"] - first, np.array(x["q"])) for x in streamed if x["status"] == "reached")
    assert len(answered) >= 150
    scale = seven.upper - seven.lower
    for (k0, q0), (k1, q1) in itertools.pairwise(answered[1:]):  # from the first answer on (it moved from home)
        step = np.max(np.abs(stream[k1] - stream[k0]) / scale)
        jump = np.max(np.abs(q1 - q0) / scale)
        assert jump <= 5.0 * step + 1e-9, (k0, k1, jump, step)
    recordings = sorted(svc.recordings.glob("*.mcap"))
    report = replay(recordings, ReplaySolvers(), ReplayTolerance(), check=False)
    assert not report.regression and report.counts()["identical"] >= 10 + len(answered), report.counts()
    checked = replay(recordings, None, ReplayTolerance(), check=True)
    assert not checked.check_problems, checked.check_problems


def test_eval_and_bench_report_each_preference_against_its_optimum(seven, tmp_path, capsys):
    from service.cli import main

    path = tmp_path / "seven.json"
    path.write_text(json.dumps(seven.description.to_dict()))
    assert main(["eval", "--prefer", "smooth", "--solvers", "policy,gn", "--instrument", str(path), "--targets", "6",
                 "--reference", "1", "--out", str(tmp_path / "eval")]) == 0
    out = capsys.readouterr().out
    assert "Preference `smooth` on held-out-7 (7 joints; a pose leaves 1 degree(s) of freedom)" in out
    assert "| policy | smooth | 100.00 % | 0 |" in out and "| gn | any |" in out
    summary = json.loads((tmp_path / "eval" / "eval_prefer_smooth.json").read_text())
    assert summary["solvers"]["policy"]["smooth"]["compared"] == 1
    # the bench's part (its full solver bench on a 7-joint chain takes minutes), on Table I: no freedom
    (bench,) = bench_prefer(Instrument.default(), None, ["nearest"], 3, 1)
    table = prefer_table(bench)
    assert "Preference `nearest` on i2snake-5dof (5 joints; a pose leaves 0 degree(s) of freedom)" in table
    assert "the preference changes nothing" in table
    assert bench["targets"] == 3 and bench["solvers"]["policy"]["nearest"]["ratio_median"] == pytest.approx(
        bench["solvers"]["policy"]["any"]["ratio_median"])
