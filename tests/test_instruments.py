"""Several instruments in one service, each with its own description and model, over a real Zenoh session; the
recording replays with each instrument's recorded description."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from service.cli import main
from service.core.description import load_description
from service.core.family import InstrumentFamily, Spread
from service.core.kinematics import Instrument
from service.edge.wire import pack, pose_fields
from service.solvers.onnx_policy import model_info, shipped_model_path, shipped_models
from tests.zenoh_helpers import client, query, start_service, stop_service

SNAKE = Instrument.from_file("snake-6dof")
TABLE_I = Instrument.default()


def _recalibrated(tmp_path: Path) -> Path:
    """Table I recalibrated: every parameter drawn inside the shipped model's family."""
    family = InstrumentFamily.around(TABLE_I.description, Spread(0.25, 0.25, 0.02))
    variant = replace(family.sample(np.random.default_rng(7)), name="left-recalibrated",
                      provenance=(("calibration", "bench, 2026-12-16"),))
    path = tmp_path / "recalibrated.json"
    path.write_text(json.dumps(variant.to_dict()))
    return path


def test_the_six_joint_snake_ships_with_a_model_of_its_own_family():
    models = {model_info(p).family.nominal.name: p for p in shipped_models()}
    assert set(models) == {"i2snake-5dof", "snake-6dof"}
    assert model_info(models["snake-6dof"]).family.structure == SNAKE.joint_types


def test_one_service_serves_instruments_of_different_descriptions_and_models_and_replays_clean(tmp_path, capsys):
    recalibrated = Instrument.from_file(_recalibrated(tmp_path))
    settings = tmp_path / "settings.json"
    settings.write_text(json.dumps({"instruments": [
        {"name": "left"},
        {"name": "right", "description": "recalibrated.json"},
        {"name": "snake", "description": "snake-6dof"}]}))
    svc = start_service(tmp_path, "--settings", str(settings))
    rng = np.random.default_rng(5)
    try:
        for name, inst in (("left", TABLE_I), ("right", recalibrated), ("snake", SNAKE)):
            with client(svc.port, instrument=name) as (session, joints, results):
                for k in range(3):
                    q = inst.random_q(rng)
                    ok, r = query(session, f"endo/ik/{name}/solve",
                                  pack({"id": f"{name}-{k}", **pose_fields(inst.fk(q)), "seed": inst.random_q(rng)
                                        .tolist()}))
                    assert ok and r["instrument"] == name and r["status"] == "reached", r
                    assert len(r["q"]) == inst.dof and np.all(inst.within_limits(np.array(r["q"])))
                    assert r["position_error_mm"] <= 0.01 and r["orientation_error_deg"] <= 0.01
                session.put(f"endo/ik/{name}/target", pack({"id": f"{name}-put", **pose_fields(inst.fk(inst.random_q(
                    rng)))}), encoding="application/msgpack")
                commands = joints.wait_for(lambda ms: any(m.get("final") for m in ms))
                assert commands and all(len(c["q"]) == inst.dof for c in commands)
                put_id = f"{name}-put"
                assert results.wait_for(lambda ms, rid=put_id: any(m["id"] == rid for m in ms))
    finally:
        stop_service(svc)
    files = sorted(svc.recordings.glob("*.mcap"))
    assert main(["replay", "--check", "--no-progress", *map(str, files)]) == 0
    checked = capsys.readouterr().out
    assert "0 problems in 12 requests" in checked
    assert "instrument snake: the recorded description 'snake-6dof'" in checked
    assert main(["replay", "--no-progress", *map(str, files)]) == 0
    replayed = capsys.readouterr().out
    assert "12 identical" in replayed and "instrument right: the recorded description 'left-recalibrated'" in replayed


def test_serve_refuses_a_model_for_an_instrument_outside_its_family_before_it_starts(tmp_path, capsys):
    code = main(["serve", "--instrument", "snake=snake-6dof", "--model", f"snake={shipped_models()[0]}",
                 "--recordings", str(tmp_path / "rec")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("endo-ik serve: instrument 'snake': no model serves 'snake-6dof'"), err
    assert "structure: the model serves 5 joints" in err and "not measured: a model of another structure" in err
    assert not (tmp_path / "rec").exists()


@pytest.mark.parametrize(("argv", "message"), [
    (["serve", "--instrument", "left=missing.json"], "instrument 'left': instrument description: no file"),
    (["serve", "--instrument", "left=policy.onnx"], "give its model with --model left=policy.onnx"),
    (["serve", "--instrument", "snake=snake-6dof", "--home-q", "0", "0", "0", "0", "0"],
     "instrument 'snake': home_q: expected 6 joint values"),
    (["serve", "--model", "nope=x.onnx"], "--model 'nope=x.onnx': no instrument 'nope' is served"),
    (["eval", "--instrument", "{tmp}/bad.json"], "--instrument: {tmp}/bad.json: joints[1].rolling_radius: expected a"
                                                 " positive radius"),
])
def test_an_instrument_that_cannot_be_served_is_one_line_naming_it(tmp_path, capsys, argv, message):
    raw = load_description().to_dict()
    raw["joints"][1]["rolling_radius"] = -1.0
    (tmp_path / "bad.json").write_text(json.dumps(raw))
    code = main([a.format(tmp=tmp_path) for a in argv] + (["--recordings", str(tmp_path / "rec")]
                                                          if argv[0] == "serve" else []))
    err = capsys.readouterr().err
    assert code == 2 and len(err.splitlines()) == 1 and message.format(tmp=tmp_path) in err, err


def test_a_recording_holds_every_instruments_description(tmp_path):
    from mcap.reader import make_reader

    svc = start_service(tmp_path, "--instrument", "left", "--instrument", "snake=snake-6dof")
    try:
        with client(svc.port, instrument="snake") as (session, _, _):
            ok, r = query(session, "endo/ik/snake/solve", pack({"id": "s", **pose_fields(SNAKE.fk(np.zeros(6)))}))
            assert ok and r["status"] == "reached"
    finally:
        stop_service(svc)
    with next(iter(svc.recordings.glob("*.mcap"))).open("rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}["endo_ik"]
    assert json.loads(meta["instrument_description.snake"])["name"] == "snake-6dof"
    assert json.loads(meta["instrument_description.left"])["name"] == "i2snake-5dof"


def test_replay_solves_with_a_given_description_and_says_so(tmp_path, capsys):
    recalibrated = _recalibrated(tmp_path)
    svc = start_service(tmp_path, "--instrument", f"left={recalibrated}")
    inst = Instrument.from_file(recalibrated)
    try:
        with client(svc.port) as (session, _, _):
            ok, r = query(session, "endo/ik/left/solve", pack({"id": "r", **pose_fields(inst.fk(inst.random_q(
                np.random.default_rng(1))))}))
            assert ok and r["status"] == "reached"
    finally:
        stop_service(svc)
    files = [str(p) for p in svc.recordings.glob("*.mcap")]
    assert main(["replay", "--no-progress", "--instrument", str(recalibrated), *files]) == 0
    out = capsys.readouterr().out
    assert "instrument left: the given description 'left-recalibrated'" in out and "1 identical" in out
    # Table I instead of the recorded recalibration: the same request, another instrument: it differs
    assert main(["replay", "--no-progress", "--instrument", "i2snake-5dof", *files]) == 1
    assert "REGRESSION" in capsys.readouterr().out


def test_bench_and_warm_up_take_an_instrument_by_description(capsys):
    from service.tools.bench import bench_solvers

    r = bench_solvers(n=8, teleop_n=4, batch_n=4, passes=1, instrument=SNAKE)
    assert r["solvers"]["policy"]["reachable"]["success_0.1mm_0.1deg"] == 1.0
    assert r["solvers"]["gn"]["reachable"]["limit_violations"] == 0
    assert main(["warm-up", "--instrument", "snake-6dof"]) == 0
    out = capsys.readouterr().out
    assert "on snake-6dof: pose reached, unreachable and timed out" in out
    assert model_info(shipped_model_path().parent / "snake6.onnx").model_id in out
