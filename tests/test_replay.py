"""Replay and self-check of recordings: the committed regression set, other models, cut files, planted lies."""

from __future__ import annotations

from pathlib import Path

import msgpack
import pytest
from mcap.writer import Writer

from service.cli import main
from service.edge.mcap_files import read_complete_records

ROOT = Path(__file__).parents[1]
REGRESSION = ROOT / "recordings" / "regression" / "session.mcap"
EARLY_MODEL = ROOT / "experiments" / "models" / "policy_descent.onnx"  # another model: the one shipped before


def run(capsys, *args: str) -> tuple[int, str]:
    code, out, _ = run_err(capsys, *args)
    return code, out


def run_err(capsys, *args: str) -> tuple[int, str, str]:
    """``endo-ik replay ARGS``: exit code, stdout, stderr."""
    code = main(["replay", *args, "--no-progress"])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_the_committed_set_replays_identically_against_the_shipped_model_twice(capsys, tmp_path):
    code, out = run(capsys, str(REGRESSION), "--json", str(tmp_path / "a.json"))
    assert code == 0, out
    assert "0 changed" in out and "OK: everything matches" in out
    code2, out2 = run(capsys, str(REGRESSION), "--json", str(tmp_path / "b.json"))
    assert code2 == 0 and out2 == out
    assert (tmp_path / "a.json").read_text() == (tmp_path / "b.json").read_text()


def test_the_committed_set_covers_every_kind_of_request(capsys):
    from service.tools.replay import read_recording

    rec = read_recording(REGRESSION)
    statuses = {r.result["status"] for r in rec.requests if r.result}
    assert statuses >= {"reached", "unreachable", "timed_out", "rejected"}
    assert any(r.start and r.start.get("max_steps") for r in rec.requests)  # a deadline's cut, replayed there
    assert any(r.dropped for r in rec.requests)
    assert {r.source for r in rec.requests if r.payload} == {"target", "solve"}
    assert {r.start["start_source"] for r in rec.requests if r.start} == {"seed", "joint_state", "last_command"}
    assert any(r.result and r.result["status"] == "unreachable" and r.result["commanded"] for r in rec.requests)


def test_another_model_reports_its_differences_and_exits_1(capsys):
    code, out = run(capsys, str(REGRESSION), "--model", str(EARLY_MODEL))
    assert code == 1
    assert "REGRESSION" in out and "| changed |" in out
    assert "max Δq" in out


def test_a_loose_tolerance_turns_small_differences_into_within(capsys, tmp_path):
    import json

    run(capsys, str(REGRESSION), "--model", str(EARLY_MODEL), "--json", str(tmp_path / "strict.json"))
    run(capsys, str(REGRESSION), "--model", str(EARLY_MODEL), "--json", str(tmp_path / "loose.json"), "--tol-q", "10",
        "--tol-position-mm", "100", "--tol-orientation-deg", "1000", "--tol-steps", "1000")
    strict = json.loads((tmp_path / "strict.json").read_text())["summary"]
    loose = json.loads((tmp_path / "loose.json").read_text())["summary"]
    # (the strict replay's own "within" are the last bits another CPU's onnxruntime kernels round differently)
    assert loose.get("within", 0) > strict.get("within", 0)
    # a changed status is never "within", however loose the numbers
    assert loose.get("changed", 0) < strict["changed"]


@pytest.mark.parametrize("fraction", [0.0005, 0.13, 0.5, 0.77, 0.999])
def test_a_recording_cut_at_any_byte_replays_what_it_holds(capsys, tmp_path, fraction):
    data = REGRESSION.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    code, out, err = run_err(capsys, str(cut))
    assert code in (0, 2), out
    if code == 0:
        assert "cut short" in out and "OK" in out
    else:
        assert err.startswith("endo-ik replay: cannot read") and err.count("\n") == 1 and not out


def test_a_file_that_is_not_mcap_exits_2(capsys, tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    code, out, err = run_err(capsys, str(junk))
    assert code == 2 and "cannot read" in err and "no MCAP records" in err and not out


def _rewrite(src: Path, dst: Path, edit, meta: dict[str, str] | None = None) -> None:
    """Copy a recording record by record; ``edit(topic, body)`` may return a changed body for a message; ``meta``
    replaces entries of the ``endo_ik`` metadata."""
    schemas, channels, messages, metas, _ = read_complete_records(src)
    topics = {c.id: c.topic for c in channels}
    with dst.open("wb") as f:
        w = Writer(f)
        w.start()
        for m in metas:
            w.add_metadata(m.name, {**m.metadata, **(meta or {})} if m.name == "endo_ik" else m.metadata)
        sid = {s.id: w.register_schema(s.name, s.encoding, s.data) for s in schemas}
        cid = {c.id: w.register_channel(c.topic, c.message_encoding, sid[c.schema_id], c.metadata) for c in channels}
        for m in messages:
            data = m.data
            topic = topics[m.channel_id]
            if not topic.endswith("/request") and "/viz/" not in topic:
                changed = edit(topic, msgpack.unpackb(data))
                if changed is not None:
                    data = msgpack.packb(changed)
            w.add_message(cid[m.channel_id], m.log_time, data, m.publish_time, m.sequence)
        w.finish()


def _edit_first(topic_suffix: str, predicate, change):
    state = {"done": False}

    def edit(topic: str, body: dict):
        if topic.endswith(topic_suffix) and not state["done"] and predicate(body):
            state["done"] = True
            change(body)
            return body
        return None

    return edit, state


def test_check_passes_the_honest_set_and_finds_a_planted_inconsistency(capsys, tmp_path):
    code, out = run(capsys, "--check", str(REGRESSION))
    assert code == 0 and "0 problems" in out
    # the first reached result claims an error 100 times smaller than its q gives
    edit, state = _edit_first("/result", lambda b: b["status"] == "reached",
                              lambda b: b.update(position_error_mm=b["position_error_mm"] / 100.0))
    edited = tmp_path / "edited.mcap"
    _rewrite(REGRESSION, edited, edit)
    assert state["done"]
    code, out = run(capsys, "--check", str(edited))
    assert code == 1
    assert "reported errors" in out and "but q gives" in out and "1 problems" in out


def test_check_finds_a_command_outside_the_limits(capsys, tmp_path):
    edit, state = _edit_first("/joints", lambda b: True, lambda b: b["q"].__setitem__(1, 1.5))  # past 0.88 rad
    edited = tmp_path / "joints.mcap"
    _rewrite(REGRESSION, edited, edit)
    assert state["done"]
    code, out = run(capsys, "--check", str(edited))
    assert code == 1 and "outside the limits" in out


def test_what_cannot_be_read_ends_in_one_line_and_exit_2(capsys, tmp_path):
    """A missing recording, a missing model, a file that is no model: one line on stderr, exit 2 (1 is a regression)."""
    cases = [
        ((str(tmp_path / "missing.mcap"),), "cannot read", "no such file or folder"),
        ((str(REGRESSION), "--model", str(tmp_path / "missing.onnx")), "model: no such file", "missing.onnx"),
        ((str(REGRESSION), "--model", str(ROOT / "tests" / "data" / "fk_golden.json")), "onnxruntime cannot load it",
         "fk_golden.json"),
        ((str(tmp_path),), "no recordings (*.mcap) in", str(tmp_path)),
        (("--export-foxglove", str(tmp_path / "v.mcap"), str(tmp_path / "missing.mcap")), "cannot read", "missing"),
    ]
    for args, fragment, name in cases:
        code, out, err = run_err(capsys, *args)
        assert code == 2, (args, out, err)
        assert err.startswith("endo-ik replay: ") and err.count("\n") == 1, err
        assert fragment in err and name in err and "Traceback" not in err and not out


def test_an_empty_file_beside_good_ones_is_skipped_with_a_note(capsys, tmp_path):
    """A 0-byte .mcap in a folder (nothing was ever written in it) does not make the folder unreadable."""
    (tmp_path / "session.mcap").write_bytes(REGRESSION.read_bytes())
    (tmp_path / "endo-ik_20260101T000000Z_1_001.mcap").write_bytes(b"")
    code, out, err = run_err(capsys, "--check", str(tmp_path))
    assert code == 0 and "0 problems" in out, out + err
    assert "skipped" in err and "endo-ik_20260101T000000Z_1_001.mcap" in err and "0 bytes" in err
    code, out, err = run_err(capsys, "--check", str(tmp_path / "endo-ik_20260101T000000Z_1_001.mcap"))
    assert code == 2 and "cannot read" in err  # named on its own, it is what it is: unreadable


def test_the_counts_agree_and_the_table_shows_real_differences_only(capsys):
    """The header and the summary count the same requests; a refused joint state is named, not a request; a
    difference within the tolerances (float noise) is summed up, not listed."""
    from service.tools.replay import is_joint_state, read_recording

    rec = read_recording(REGRESSION)
    states = sum(is_joint_state(r) for r in rec.requests)
    requests = len(rec.requests) - states
    assert states >= 1
    code, out = run(capsys, str(REGRESSION))
    assert code == 0
    header, summary = out.splitlines()[0], next(line for line in out.splitlines() if line.startswith("replay: "))
    assert f"{requests} requests, {states} refused joint state" in header
    assert summary.startswith(f"replay: {requests} requests: ") and f"{states} refused joint state" in summary
    assert "| within |" not in out  # the table lists changed requests only
    if "within tolerance (" in summary:  # the noise, summed up
        assert "largest differences" in summary
    code, out = run(capsys, str(REGRESSION), "--model", str(EARLY_MODEL))
    assert code == 1 and "| changed |" in out and "| within |" not in out
