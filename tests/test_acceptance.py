"""Instruments accepted by measurement (service/solvers/acceptance.py): one outside every family that the shipped
models solve is measured and served, one they do not solve is refused with its figure, a strict site refuses both;
the measurement is deterministic, goes into the status and the recording, and replay measures it again."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from service.cli import main
from service.core.description import load_description
from service.core.kinematics import Instrument, orientation_error_deg, position_error_mm
from service.edge.config import InstrumentSettings, SettingsError
from service.edge.wire import pack, pose_fields
from service.solvers.acceptance import (
    STOP_AFTER_MISSES,
    VALIDATION_TARGETS,
    Measurement,
    NoModelServes,
    accept,
    measure,
    same_figure,
    validation_draw,
)
from service.solvers.onnx_policy import model_info, shipped_models
from service.solvers.policy import PolicySolver
from service.tools.replay import ReplaySolvers, ReplayTolerance, replay
from tests.test_replay import _rewrite
from tests.zenoh_helpers import client, query, start_service, stop_service

TABLE_I = load_description("i2snake-5dof")
# a tool of 40 mm: outside Table I's family (±25 %) and the shared model's (at most 25 mm); the shared model solves it
LONG_TOOL = replace(TABLE_I, name="i2snake-tool-40", tool_length=40.0)
# bends and roll of ±3.14 rad: outside every family (the shared model's bends reach 1.96 rad), and not solved (bends
# of ±3 rad are: 3000 of 3000 with the shared model's 32 restarts)
FOLDING = replace(TABLE_I, name="i2snake-bends-pi", joints=(
    TABLE_I.joints[0], *(replace(j, lower=-3.14, upper=3.14) for j in TABLE_I.joints[1:5])))
POSE_MODELS = [p for p in shipped_models() if "pose" in model_info(p).goals]
HELD_OUT = Path("tests/data/held_out_6.json")  # six joints, inside the shared model's family


@pytest.fixture(scope="module")
def long_tool() -> Instrument:
    return Instrument(LONG_TOOL)


@pytest.fixture(scope="module")
def accepted(long_tool):
    return accept(long_tool)


def test_an_instrument_inside_a_family_is_served_by_it_unmeasured():
    a = accept(Instrument(TABLE_I))
    assert a.by == "family" and a.measurement is None and a.candidates[-1].family is None
    assert a.to_dict() == {"by": "family"}


def test_an_instrument_outside_every_family_that_a_model_solves_is_measured_and_served(accepted, long_tool):
    assert accepted.by == "measurement"
    m = accepted.measurement
    assert m is not None and m.accepted and m.targets == m.solved == m.reached == VALIDATION_TARGETS
    assert m.outside_limits == 0 and m.worst == () and m.miss_rate_upper < 0.001
    assert m.description_sha256 == LONG_TOOL.sha256 and m.model_id == accepted.solver.model_id
    assert m.position_mm_max <= m.tolerance_mm and m.orientation_deg_max <= m.tolerance_deg
    assert "3000/3000 reachable targets reached" in m.figure()
    # every candidate is named, each with its family's reason
    assert {c.path.name for c in accepted.candidates} == {p.name for p in POSE_MODELS}
    assert all("tool_length = 40 mm" in (c.family or "") or "structure" in (c.family or "")
               for c in accepted.candidates)
    # what it says it measured is so: the targets drawn again and solved again reach, by the numpy kinematics
    q_target, q_start = validation_draw(long_tool, 50)
    for i in range(50):
        r = accepted.solver.solve(long_tool.fk(q_target[i]), q_start[i])
        tip = long_tool.fk(r.q)
        assert r.status == "reached" and position_error_mm(tip, long_tool.fk(q_target[i])) <= m.tolerance_mm
        assert orientation_error_deg(tip, long_tool.fk(q_target[i])) <= m.tolerance_deg


def test_the_measurement_is_one_figure_for_one_model_and_description(accepted):
    solver = accepted.solver
    first, again = measure(solver, 400), measure(solver, 400)
    assert same_figure(first, again) and first.to_dict() != {}
    assert Measurement.from_dict(json.loads(first.to_json())) == first
    other = measure(solver, 400, seed=1)  # other targets: another largest error
    assert not same_figure(first, other) and other.seed == 1


def test_an_instrument_no_model_solves_is_refused_with_its_figure_and_worst_targets():
    inst = Instrument(FOLDING)
    with pytest.raises(NoModelServes) as err:
        accept(inst)
    text = str(err.value)
    assert text.startswith("no model serves 'i2snake-bends-pi'")
    assert all(f"- {p.name}: " in text for p in POSE_MODELS), text  # every candidate and why, in one message
    measured = [c for c in err.value.candidates if c.measurement is not None]
    assert measured and all(not c.measurement.accepted for c in measured)
    m = measured[0].measurement
    assert m.reached < m.solved and "measured and refused" in text and "worst: target" in text
    stopped = [c.measurement for c in measured if c.measurement.solved < c.measurement.targets]
    assert stopped and all(s.solved - s.reached == STOP_AFTER_MISSES for s in stopped)  # a model that missed 25
    # its worst target is a real miss: drawn again from its index, solved again, it is not reached
    solver = PolicySolver.load(measured[0].path, inst, check_family=False)
    worst = m.worst[0]
    q_target, q_start = validation_draw(inst, worst.index + 1)
    np.testing.assert_array_equal(q_target[worst.index], worst.q_target)
    r = solver.solve(inst.fk(q_target[worst.index]), q_start[worst.index])
    assert r.status != "reached" and float(position_error_mm(inst.fk(r.q), inst.fk(q_target[worst.index]))) == \
        pytest.approx(worst.position_mm, rel=1e-9)


def test_a_strict_site_refuses_what_no_family_covers_without_measuring(long_tool):
    with pytest.raises(NoModelServes) as err:
        accept(long_tool, strict=True)
    assert all(c.measurement is None and "family_only" in (c.why_not_measured or "") for c in err.value.candidates)
    assert accept(Instrument(TABLE_I), strict=True).by == "family"


def test_validate_prints_the_verdict_and_exits_by_it(tmp_path, capsys):
    folding, long = tmp_path / "folding.json", tmp_path / "long.json"
    folding.write_text(json.dumps(FOLDING.to_dict()))
    long.write_text(json.dumps(LONG_TOOL.to_dict()))
    assert main(["validate", str(long), "--targets", "300"]) == 0
    out = capsys.readouterr().out
    assert "served by policy-" in out and "(by measurement)" in out and "300/300 reachable targets" in out
    assert main(["validate", "i2snake-5dof", "--measure", "--targets", "200"]) == 0  # a family's member, measured
    out = capsys.readouterr().out
    assert "(by its family)" in out and "measured (--measure): 200/200 reachable targets" in out
    assert main(["validate", str(long), "--family-only"]) == 1
    assert "no model serves" in capsys.readouterr().err
    assert main(["validate", str(folding), "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["served"] is False and {Path(c["model"]).name for c in report["candidates"]} == \
        {p.name for p in POSE_MODELS}


def test_serve_measures_at_start_says_so_in_status_and_recording_and_replay_measures_it_again(tmp_path, capsys,
                                                                                                 long_tool):
    path = tmp_path / "long.json"
    path.write_text(json.dumps(LONG_TOOL.to_dict()))
    svc = start_service(tmp_path, "--instrument", f"long={path}", timeout_s=240.0)
    rng = np.random.default_rng(3)
    try:
        with client(svc.port, instrument="long") as (session, _, _):
            ok, status = query(session, "endo/ik/long/status", b"")
            assert ok and status["acceptance"]["by"] == "measurement", status
            figure = status["acceptance"]["measurement"]
            assert figure["accepted"] and figure["reached"] == VALIDATION_TARGETS
            assert figure["description_sha256"] == LONG_TOOL.sha256
            for k in range(3):
                ok, r = query(session, "endo/ik/long/solve", pack({"id": f"long-{k}", **pose_fields(
                    long_tool.fk(long_tool.random_q(rng))), "seed": long_tool.random_q(rng).tolist()}))
                assert ok and r["status"] == "reached", r
    finally:
        stop_service(svc)
    assert "served by measurement: 3000/3000" in svc.log()
    (recording,) = sorted(svc.recordings.glob("*.mcap"))
    with recording.open("rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}["endo_ik"]
    recorded = json.loads(meta["acceptance.long"])
    assert recorded["by"] == "measurement" and same_figure(Measurement.from_dict(recorded["measurement"]),
                                                           Measurement.from_dict(figure))
    report = replay([recording], ReplaySolvers(), ReplayTolerance(), check=False)
    assert report.counts()["identical"] == 3 and not report.check_problems and not report.regression
    assert any("long: measured again, the recorded figure" in n for n in report.instruments), report.instruments
    # a recording whose figure says otherwise is a regression
    edited = dict(recorded, measurement={**recorded["measurement"], "position_mm_max": 0.0})
    forged = tmp_path / "forged.mcap"
    _rewrite(recording, forged, lambda topic, body: None, meta={"acceptance.long": json.dumps(edited)})
    forged_report = replay([forged], ReplaySolvers(), ReplayTolerance(), check=False)
    assert forged_report.regression and "acceptance of long: measured" in forged_report.check_problems[0]["problem"]


def test_the_restarts_setting_is_served_recorded_and_replayed_as_served(tmp_path):
    """An instrument served with restarts 0 (the setting, in place of the shared model's 32): a target only a
    restart reaches is answered unreachable, the recording's formulation says 0, and replay solves as served."""
    inst = Instrument.from_file(HELD_OUT)
    with pytest.raises(SettingsError, match="restarts: expected an integer in"):
        InstrumentSettings("arm", restarts=-1)
    as_shipped = PolicySolver.load(None, inst)
    assert as_shipped.formulation.restarts == 32
    one_start = PolicySolver.load(None, inst, restarts=0)
    rng = np.random.default_rng(11)
    targets, starts = inst.fk(inst.random_q(rng, 40)), inst.random_q(rng, 40)
    needs_restart = [i for i in range(40) if one_start.solve(targets[i], starts[i]).status != "reached"
                     and as_shipped.solve(targets[i], starts[i]).status == "reached"]
    assert needs_restart
    settings = tmp_path / "settings.json"
    settings.write_text(json.dumps({"instruments": [{"name": "arm", "description": str(HELD_OUT.resolve()),
                                                     "restarts": 0}]}))
    svc = start_service(tmp_path, "--settings", str(settings), instrument="arm", timeout_s=240.0)
    try:
        with client(svc.port, instrument="arm") as (session, _, _):
            for i in needs_restart[:3]:
                ok, r = query(session, "endo/ik/arm/solve", pack({"id": f"arm-{i}", **pose_fields(targets[i]),
                                                                  "seed": starts[i].tolist()}))
                assert ok and r["status"] == "unreachable", r
    finally:
        stop_service(svc)
    (recording,) = sorted(svc.recordings.glob("*.mcap"))
    with recording.open("rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}["endo_ik"]
    assert json.loads(meta["formulation.arm"])["restarts"] == 0
    report = replay([recording], ReplaySolvers(), ReplayTolerance(), check=False)
    assert report.counts()["identical"] == len(needs_restart[:3]) and not report.regression
