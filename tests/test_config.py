"""The service's configuration (one ServiceConfig: defaults, a ``--settings`` file, the options on top) and
the command line's expected failures (one line, exit code 2), checked in this process; and a real service
serving what its settings file says."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from service.cli import COMMANDS_GROUP, build_parser, main, serve_config
from service.edge.config import (
    DEFAULT_LISTEN,
    DEFAULT_PREFIX,
    ClientSettings,
    InstrumentSettings,
    RecorderConfig,
    ServiceConfig,
    SettingsError,
    ZenohSettings,
)
from service.tools.spawn import free_port
from tests.pages import guide_text

ROOT = Path(__file__).parents[1]


EXAMPLE = {
    "prefix": "clinic/ik",
    "instruments": [
        {"name": "left", "polish": True, "near_position_mm": 0.5, "home_q": [10.0, 0.0, 0.0, 0.0, 0.0]},
        {"name": "right", "model": "models/right.onnx", "near_orientation_deg": 2.0},
    ],
    "zenoh": {"mode": "peer", "listen": ["tcp/0.0.0.0:7447"], "scout": False},
    "recorder": {"folder": "/data/recordings", "max_bytes": 67108864, "max_seconds": 900, "flush_seconds": 0.5},
    "summary_seconds": 30,
    "viz": "final",
}


def _settings(tmp_path: Path, raw: dict) -> Path:
    path = tmp_path / "settings.json"
    path.write_text(json.dumps(raw))
    return path


def _help(capsys, *command: str) -> str:
    """``endo-ik [COMMAND] --help``, whitespace collapsed."""
    with pytest.raises(SystemExit) as exit_:
        build_parser().parse_args([*command, "--help"])
    assert exit_.value.code == 0
    return " ".join(capsys.readouterr().out.split())


def _serve(*argv: str) -> ServiceConfig:
    return serve_config(build_parser().parse_args(["serve", *argv]))


def test_a_settings_file_sets_every_part_of_the_configuration_relative_to_its_folder(tmp_path, monkeypatch):
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    config = ServiceConfig.from_file(_settings(tmp_path, EXAMPLE))
    left, right = config.instruments
    assert config.prefix == "clinic/ik" and config.viz == "final" and config.summary_seconds == 30.0
    assert left == InstrumentSettings("left", polish=True, near_position_mm=0.5, home_q=(10.0, 0.0, 0.0, 0.0, 0.0))
    assert right == InstrumentSettings("right", model=tmp_path / "models/right.onnx", near_orientation_deg=2.0)
    assert config.zenoh == ZenohSettings("peer", ("tcp/0.0.0.0:7447",), (), None, False)
    assert config.recorder == RecorderConfig(Path("/data/recordings"), 64 * 1024 * 1024, 900.0, 0.5)
    # the JSON form is a settings file: the recordings keep it (metadata `configuration`), it reads back the same
    assert ServiceConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    assert ServiceConfig.from_dict({}) == ServiceConfig()
    assert left.prefer == "nearest"  # the default: a stream's least motion
    smooth = ServiceConfig.from_dict({"instruments": [{"name": "left", "prefer": "smooth"}]}).instruments[0]
    assert smooth.prefer == "smooth" and ServiceConfig.from_dict(
        json.loads(json.dumps(ServiceConfig(instruments=(smooth,)).to_dict()))).instruments[0].prefer == "smooth"


@pytest.mark.parametrize(("raw", "message"), [
    ({"prefixx": "a"}, "settings: unknown key 'prefixx'"),
    ({"zenoh": {"lissten": []}}, "settings.zenoh: unknown key 'lissten'"),
    ({"instruments": [{"name": "left", "home": [0, 0, 0, 0, 0]}]}, "settings.instruments[0]: unknown key 'home'"),
    ({"recorder": {"flush_seconds": "1"}}, "settings.recorder.flush_seconds: expected a number"),
    ({"recorder": {"max_bytes": 1.5}}, "settings.recorder.max_bytes: expected an integer"),
    ({"instruments": [{"model": "m.onnx"}]}, "settings.instruments[0]: missing key 'name'"),
    ({"instruments": [{"name": "left", "polish": "yes"}]}, "settings.instruments[0].polish: expected true or false"),
    ({"instruments": [{"name": "a/b"}]}, "instrument name: expected a name"),
    ({"instruments": [{"name": "left"}, {"name": "left"}]}, "each instrument once"),
    ({"instruments": []}, "instruments: expected at least one"),
    ({"zenoh": {"mode": "brokered"}}, "zenoh.mode: expected one of peer, client, router"),
    ({"viz": "all"}, "viz: expected one of final, steps, off"),
    ({"prefix": "endo/*"}, "prefix: expected a key expression"),
    ({"instruments": [{"name": "left", "prefer": "closest"}]},
     "settings.instruments[0].prefer: expected one of nearest, smooth, any, got 'closest'"),
    ({"instruments": [{"name": "left", "prefer": 1}]}, "settings.instruments[0].prefer: expected one of"),
    ([], "settings: expected an object"),
])
def test_a_settings_file_is_refused_with_the_key_it_cannot_take(tmp_path, raw, message):
    with pytest.raises(SettingsError, match=re.escape(message)):
        ServiceConfig.from_file(_settings(tmp_path, raw))


def test_the_command_line_applies_on_top_of_the_settings_file(tmp_path, monkeypatch):
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    path = _settings(tmp_path, EXAMPLE)
    assert _serve("--settings", str(path)) == ServiceConfig.from_file(path)
    config = _serve("--settings", str(path), "--instrument", "right=snake.json", "--model", "right=other.onnx",
                    "--instrument", "third",
                    "--polish", "third", "--prefix", "endo/x", "--listen", "tcp/127.0.0.1:9", "--rotate-mb", "3",
                    "--rotate-minutes", "2", "--flush-seconds", "0.25", "--recordings", "rec", "--viz", "off",
                    "--summary-seconds", "5", "--home-q", "5", "0", "0", "0", "0", "--scout")
    right, third = config.instruments  # the instruments the command line names, each as the file has it
    assert right == InstrumentSettings("right", Path("snake.json"), Path("other.onnx"), near_orientation_deg=2.0,
                                       home_q=(5.0, 0.0, 0.0, 0.0, 0.0))
    assert third == InstrumentSettings("third", polish=True, home_q=(5.0, 0.0, 0.0, 0.0, 0.0))
    assert config.prefix == "endo/x" and config.viz == "off" and config.summary_seconds == 5.0
    assert config.zenoh.listen == ("tcp/127.0.0.1:9",) and config.zenoh.scout
    assert config.recorder == RecorderConfig(Path("rec"), 3 * 1024 * 1024, 120.0, 0.25)
    assert _serve("--settings", str(path), "--no-scout", "--polish", "all").instruments[1].polish
    with pytest.raises(SettingsError, match="--polish: no instrument 'middle'"):
        _serve("--polish", "middle")


def test_without_options_the_defaults_are_the_dataclasses_and_a_zenoh_file_brings_its_own_listen(monkeypatch, capsys):
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    monkeypatch.delenv("ENDO_IK_RECORDINGS", raising=False)
    assert _serve() == ServiceConfig()
    assert ServiceConfig().zenoh.listen_endpoints == (DEFAULT_LISTEN,)
    assert _serve("--config", "z.json5").zenoh.listen_endpoints == ()
    monkeypatch.setenv("ZENOH_CONFIG", "env.json5")
    monkeypatch.setenv("ENDO_IK_RECORDINGS", "/data/rec")
    config = _serve()
    assert config.zenoh.config_file == Path("env.json5") and config.zenoh.listen_endpoints == ()
    assert config.recorder.folder == Path("/data/rec")
    flat = _help(capsys, "serve")  # the help says the dataclasses' defaults
    defaults = ServiceConfig()
    for text in (f"default {defaults.prefix}", f"default {DEFAULT_LISTEN}", f"default {defaults.zenoh.mode}",
                 f"default {defaults.recorder.flush_seconds:g} s", f"default {defaults.recorder.max_bytes >> 20} MiB",
                 f"default {defaults.recorder.max_seconds / 60:g} minutes", f"default {defaults.summary_seconds:g} s"):
        assert text in flat, text
    client = ClientSettings()
    assert client.prefix == DEFAULT_PREFIX and client.connect == (DEFAULT_LISTEN,)


def test_the_defaults_are_written_once_in_the_service():
    for literal in ('"endo/ik"', "7447"):
        hits = [f"{p.relative_to(ROOT)}:{n}" for p in sorted((ROOT / "service").rglob("*.py"))
                for n, line in enumerate(p.read_text().splitlines(), 1) if literal in line]
        assert len(hits) == 1 and hits[0].startswith("service/edge/config.py:"), (literal, hits)


def test_the_training_commands_come_from_an_entry_point_of_the_training_package(capsys):
    from importlib.metadata import entry_points

    assert [ep.value for ep in entry_points(group=COMMANDS_GROUP)] == ["training.commands:add_commands"]
    commands = "{serve,router,site,client,health,warm-up,model-info,validate,bench,replay,eval,train,export}"
    assert commands in _help(capsys)
    assert "--resume" in _help(capsys, "train") and "--checkpoint" in _help(capsys, "export")


@pytest.mark.parametrize(("argv", "message"), [
    (["serve", "--settings", "{tmp}/missing.json"], "endo-ik serve: settings file {tmp}/missing.json: "),
    (["serve", "--settings", "{tmp}/bad.json"], "endo-ik serve: {tmp}/bad.json: settings.zenoh: unknown key 'lisen'"),
    (["serve", "--home-q", "99", "0", "0", "0", "0", "--recordings", "{tmp}/rec"],
     "endo-ik serve: instrument 'left': home_q: expected 5 joint values inside the limits"),
    (["serve", "--config", "{tmp}/missing.json5", "--recordings", "{tmp}/rec"],
     "endo-ik serve: zenoh config file {tmp}/missing.json5: "),
    (["client", "--connect", "tcp/127.0.0.1:{port}", "--position", "0", "0", "50", "--timeout", "1"],
     "endo-ik client: cannot reach the service: nothing answers at tcp/127.0.0.1:{port} (no service or router"),
    # Zenoh's own errors in the product's words: no Rust types, no source locations
    (["serve", "--listen", "nonsense", "--recordings", "{tmp}/rec"],
     "endo-ik serve: zenoh settings: not a Zenoh endpoint: 'nonsense' (expected PROTOCOL/ADDRESS:PORT"),
    (["serve", "--listen", "foo/127.0.0.1:{port}", "--recordings", "{tmp}/rec"],
     "endo-ik serve: zenoh: cannot open the session (listen foo/127.0.0.1:{port}): no such Zenoh protocol: 'foo'"),
    (["serve", "--mode", "client", "--connect", "tcp/127.0.0.1:{port}", "--recordings", "{tmp}/rec"],
     "endo-ik serve: zenoh: cannot open the session (connect tcp/127.0.0.1:{port}): nothing answers at "
     "tcp/127.0.0.1:{port}"),
    (["serve", "--goal-model", "left={tmp}/none.onnx", "--recordings", "{tmp}/rec"],
     "endo-ik serve: instrument 'left': goal model: no such file {tmp}/none.onnx"),
    (["client"], "endo-ik client: give --position"),
    (["eval", "--solvers", "dls,nope"], "endo-ik eval: --solvers: unknown solver 'nope'"),
])
def test_an_expected_failure_is_one_line_and_exit_code_2(tmp_path, capsys, argv, message):
    (tmp_path / "bad.json").write_text(json.dumps({"zenoh": {"lisen": []}}))
    port = str(free_port())
    code = main([a.format(tmp=tmp_path, port=port) for a in argv])
    err = capsys.readouterr().err
    assert code == 2 and len(err.splitlines()) == 1 and err.startswith(message.format(tmp=tmp_path, port=port)), err
    assert not (tmp_path / "rec").exists()  # refused before anything started


def test_a_port_in_use_is_said_in_one_line(tmp_path, capsys):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        code = main(["serve", "--listen", f"tcp/127.0.0.1:{port}", "--recordings", str(tmp_path / "rec")])
    err = capsys.readouterr().err
    assert code == 2 and err == (f"endo-ik serve: zenoh: cannot open the session (listen tcp/127.0.0.1:{port}): "
                                 f"cannot listen on tcp/127.0.0.1:{port}: the address is in use (another service, "
                                 "or another program, there)\n")
    assert not (tmp_path / "rec").exists()


def test_no_result_names_the_endpoint_of_a_config_file_and_the_access_rules(tmp_path, capsys):
    port = free_port()
    (tmp_path / "client.json5").write_text(json.dumps({"connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}))
    from service.edge.client import no_answer_hint

    hint = no_answer_hint(ClientSettings(connect=(), config_file=tmp_path / "client.json5"))
    assert f"reachable at tcp/127.0.0.1:{port}?" in hint and "access control" in hint and "role" in hint
    assert "[]" not in hint


def test_the_service_serves_what_its_settings_file_says_and_records_it(tmp_path, instrument):
    import numpy as np
    from mcap.reader import make_reader

    from service.edge.wire import pack, pose_fields
    from tests.zenoh_helpers import client, query, start_service, stop_service

    q = np.array([12.0, 0.2, 0.1, -0.3, 0.2])
    path = _settings(tmp_path, {"prefix": "clinic/ik", "instruments": [
        {"name": "right", "home_q": q.tolist(), "near_position_mm": 2.0, "near_orientation_deg": 2.0}]})
    svc = start_service(tmp_path, "--settings", str(path), prefix="clinic/ik", instrument="right")
    try:
        with client(svc.port, prefix="clinic/ik", instrument="right") as (session, joints, _):
            T = instrument.fk(q + np.array([0.3, 0.0, 0.0, 0.0, 0.0]))  # near home_q: its final q only
            target = {"id": "near-home", **pose_fields(T)}
            ok, result = query(session, "clinic/ik/right/solve", pack(target))
            assert ok and result["status"] == "reached" and result["instrument"] == "right"
            commands = joints.wait_for(lambda ms: any(m.get("final") for m in ms))
            assert [c["final"] for c in commands if c["id"] == "near-home"] == [True]
    finally:
        stop_service(svc)
    with next(iter(svc.recordings.glob("*.mcap"))).open("rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}["endo_ik"]
    served = ServiceConfig.from_dict(json.loads(meta["configuration"]))
    # recorded as served: the home and speed bounds the instrument's description filled in
    assert served.prefix == "clinic/ik"
    assert served.instruments == tuple(i.resolved(instrument) for i in ServiceConfig.from_file(path).instruments)
    assert served.recorder.folder == svc.recordings and served.zenoh.listen == (f"tcp/127.0.0.1:{svc.port}",)


def test_the_guides_settings_example_is_a_valid_settings_file(tmp_path):
    text = guide_text()
    block = re.search(r"`endo-ik serve --settings FILE\.json`.*?```json\n(.*?)```", text, flags=re.S)
    assert block, "the guide shows a settings file after `endo-ik serve --settings FILE.json`"
    config = ServiceConfig.from_file(_settings(tmp_path, json.loads(block.group(1))))
    assert [i.name for i in config.instruments] == ["left", "right", "snake"]
    assert config.instruments[0].polish and config.instruments[0].home_q == (10.0, 0.0, 0.0, 0.0, 0.0)
    assert config.recorder.folder == Path("/data/recordings")
