"""Any Zenoh client: JSON beside msgpack against the live service, as the stock zenoh-python examples send it.

JSON is read by the sample's encoding or, when that is text or Zenoh's default bytes, by content; a query is
answered in the format it came in; what the service publishes stays msgpack; the recording keeps each
request's exact bytes on the channel of its format, and replay reads it back.
"""

from __future__ import annotations

import json
import time

import msgpack
import pytest
import zenoh
from mcap.reader import make_reader

from service.cli import main
from service.edge.site import existing_local_site
from service.edge.wire import check_schema
from tests import zenoh_examples
from tests.zenoh_helpers import client, client_config, start_service, stop_service

TARGET = {"id": "json-1", "position": [-7.4923, -5.2385, 56.8988],
          "orientation": [0.144254039, -0.031966349, -0.988893118, 0.016103584]}


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    svc = start_service(tmp_path_factory.mktemp("any_client"))
    yield svc
    stop_service(svc)


def stock(svc, user: str = "console") -> list[str]:
    """The stock examples' options for this service: the local demo's user's configuration (``-c``), a client of
    the service's endpoint, multicast scouting off."""
    site = existing_local_site()
    assert site is not None
    return ["-c", str(site.client_config(user)), "-e", f"tcp/127.0.0.1:{svc.port}", "-m", "client",
            "--no-multicast-scouting"]


def received(line: str) -> tuple[str, str]:
    """``(key, text)`` of a z_get line ``>> Received ('key': 'text')``."""
    head, _, text = line.removeprefix(">> Received ('").partition("': '")
    return head, text.removesuffix("')")


def test_z_put_of_a_json_target_is_solved_and_no_other_user_sees_the_target(service):
    """A stock z_put with a console's configuration is solved; a stock z_sub of the target key, a console's or a
    monitor's, sees nothing: targets are for the service alone (the access rules)."""
    with zenoh_examples.z_sub([*stock(service), "-k", "endo/ik/left/target"]) as console_sub, \
            zenoh_examples.z_sub([*stock(service, "monitor"), "-k", "endo/ik/left/target"]) as monitor_sub, \
            client(service.port) as (_, joints, results):
        time.sleep(0.5)
        out = zenoh_examples.z_put([*stock(service), "-k", "endo/ik/left/target", "-p", json.dumps(TARGET)])
        assert out[-1].startswith("Putting Data ('endo/ik/left/target'")
        msgs = results.wait_for(lambda m: any(r["id"] == "json-1" for r in m))
        result = next(r for r in msgs if r["id"] == "json-1")
        assert result["status"] == "reached" and result["commanded"], result
        joints.wait_for(lambda m: any(c["id"] == "json-1" and c["final"] for c in m))
        time.sleep(0.3)
    assert not [line for line in console_sub + monitor_sub if "Received" in line]


def test_z_get_of_a_json_target_gets_a_json_result(service):
    out = zenoh_examples.z_get([*stock(service), "-s", "endo/ik/left/solve", "-p", json.dumps({**TARGET, "id": "j2"})])
    key, text = received(out[-1])
    result = json.loads(text)
    assert key == "endo/ik/left/solve" and result["id"] == "j2" and result["status"] == "reached"
    check_schema("ik_result", result)


def test_a_json_query_is_answered_with_encoding_application_json_and_msgpack_stays_msgpack(service):
    with zenoh.open(client_config(service.port)) as session:
        for rid, payload, encoding, expected in [
            ("j3", json.dumps({**TARGET, "id": "j3"}), zenoh.Encoding.APPLICATION_JSON, "application/json"),
            ("j4", json.dumps({**TARGET, "id": "j4"}), zenoh.Encoding.TEXT_PLAIN, "application/json"),
            ("j5", json.dumps({**TARGET, "id": "j5"}), None, "application/json"),
            ("j6", msgpack.packb({**TARGET, "id": "j6"}), zenoh.Encoding("application/msgpack"), "application/msgpack"),
        ]:
            kwargs = {"encoding": encoding} if encoding is not None else {}
            reply = next(iter(session.get("endo/ik/left/solve", payload=payload, timeout=20.0, **kwargs)))
            assert reply.ok is not None and str(reply.ok.encoding) == expected
            data = reply.ok.payload.to_bytes()
            body = json.loads(data) if expected == "application/json" else msgpack.unpackb(data)
            assert body["status"] == "reached" and body["id"] == rid


@pytest.mark.parametrize(("payload", "encoding", "fragment"), [
    ("hello", None, "not valid JSON"),
    ("hello", "application/msgpack", "not a msgpack map"),
    (json.dumps(TARGET), "application/msgpack", "not a msgpack map"),
])
def test_a_payload_in_neither_encoding_is_told_what_the_service_accepts(service, payload, encoding, fragment):
    with zenoh.open(client_config(service.port)) as session:
        kwargs = {"encoding": zenoh.Encoding(encoding)} if encoding else {}
        reply = next(iter(session.get("endo/ik/left/solve", payload=payload, timeout=20.0, **kwargs)))
    assert reply.err is not None
    data = reply.err.payload.to_bytes()
    result = json.loads(data) if str(reply.err.encoding) == "application/json" else msgpack.unpackb(data)
    assert str(reply.err.encoding) == ("application/msgpack" if encoding else "application/json")
    assert result["status"] == "rejected" and fragment in result["message"], result
    assert "msgpack map (encoding application/msgpack)" in result["message"]
    assert "JSON object (encoding application/json" in result["message"]
    assert "trailing bytes" not in result["message"]


def test_status_is_readable_as_json(service):
    by_parameter = zenoh_examples.z_get([*stock(service), "-s", "endo/ik/left/status?format=json"])
    by_payload = zenoh_examples.z_get([*stock(service), "-s", "endo/ik/left/status", "-p", "{}"])
    for out in (by_parameter, by_payload):
        key, text = received(out[-1])
        status = json.loads(text)
        assert key == "endo/ik/left/status" and status["instrument"] == "left" and status["requests"] >= 0
    with zenoh.open(client_config(service.port)) as session:  # without either, msgpack as before
        reply = next(iter(session.get("endo/ik/left/status", timeout=20.0)))
        assert str(reply.ok.encoding) == "application/msgpack"
        assert msgpack.unpackb(reply.ok.payload.to_bytes())["instrument"] == "left"


def test_a_json_joint_state_is_a_start(service):
    with zenoh.open(client_config(service.port, "robot")) as robot:
        robot.put("endo/ik/left/joint_state", json.dumps({"q": [10.0, 0.0, 0.0, 0.0, 0.0]}))
        time.sleep(0.5)
    with zenoh.open(client_config(service.port)) as session:
        reply = next(iter(session.get("endo/ik/left/solve", payload=json.dumps({**TARGET, "id": "after-js"}),
                                      timeout=20.0)))
    assert json.loads(reply.ok.payload.to_bytes())["start_source"] == "joint_state"


def test_the_recording_keeps_json_requests_on_their_own_channel_and_replays_them(tmp_path, capsys):
    svc = start_service(tmp_path)
    try:
        zenoh_examples.z_get([*stock(svc), "-s", "endo/ik/left/solve", "-p", json.dumps({**TARGET, "id": "rec-1"})])
        zenoh_examples.z_get([*stock(svc), "-s", "endo/ik/left/solve", "-p", "hello"])
        with zenoh.open(client_config(svc.port)) as session:
            reply = next(iter(session.get("endo/ik/left/solve", payload=msgpack.packb({**TARGET, "id": "rec-2"}),
                                          encoding=zenoh.Encoding("application/msgpack"), timeout=20.0)))
            assert reply.ok is not None
    finally:
        stop_service(svc)
    files = sorted(svc.recordings.glob("*.mcap"))
    requests = {}
    for path in files:
        with path.open("rb") as f:
            for _, channel, message in make_reader(f).iter_messages():
                if channel.topic == "/endo_ik/left/request":
                    requests[message.data] = (channel.message_encoding, channel.metadata["source"])
    assert requests[json.dumps({**TARGET, "id": "rec-1"}).encode()] == ("json", "solve")  # the exact bytes
    assert requests[b"hello"] == ("json", "solve")  # read (and refused) as JSON: its channel says so
    assert requests[msgpack.packb({**TARGET, "id": "rec-2"})] == ("msgpack", "solve")
    assert main(["replay", *map(str, files), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "3 requests: 3 identical" in out and "OK" in out
    assert main(["replay", "--check", *map(str, files), "--no-progress"]) == 0
