from __future__ import annotations

import json

import numpy as np

from service.cli import main
from service.tools.evaluate import make_targets


def test_targets_follow_the_protocol(instrument):
    t = make_targets(instrument, 200, seed=5)
    reach, scaled = t.half == "reachable", t.half == "scaled"
    assert reach.sum() == 100 and scaled.sum() == 100
    assert np.all(instrument.within_limits(t.q_targets[reach]))
    assert not np.all(instrument.within_limits(t.q_targets[scaled]))
    assert np.all(instrument.within_limits(t.q_starts))
    np.testing.assert_allclose(instrument.fk(t.q_targets), t.targets2base)
    # Same seed, same targets; another seed, other targets.
    np.testing.assert_array_equal(make_targets(instrument, 200, seed=5).targets2base, t.targets2base)
    assert not np.allclose(make_targets(instrument, 200, seed=6).targets2base, t.targets2base)
    # The scaled half is the reachable half's distribution times 1.2.
    rng = np.random.default_rng(5)
    q = instrument.random_q(rng, 200)
    np.testing.assert_allclose(t.q_targets[100:], 1.2 * q[100:])


def test_eval_command_writes_table_json_and_box_plot(tmp_path, capsys):
    assert main(["eval", "--solvers", "dls", "--targets", "60", "--seed", "3", "--out", str(tmp_path),
                 "--no-progress"]) == 0
    summary = json.loads((tmp_path / "eval.json").read_text())
    dls = summary["solvers"]["dls"]
    assert dls["reachable"]["targets"] == 30 and dls["scaled"]["targets"] == 30
    assert dls["reachable"]["success_rate"]["0.1mm_0.1deg"] == 1.0
    assert dls["reachable"]["limit_violations"] == 0 and dls["scaled"]["limit_violations"] == 0
    assert dls["reachable"]["position_error_mm"]["max"] <= 0.01
    assert dls["scaled"]["position_error_mm"]["median"] > dls["reachable"]["position_error_mm"]["median"]
    assert sum(dls["scaled"]["status"].values()) == 30
    table = (tmp_path / "eval.md").read_text()
    assert "| dls | reachable |" in table and "| dls | scaled |" in table
    assert (tmp_path / "eval_boxplot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| dls | reachable |" in capsys.readouterr().out


def test_best_effort_comparison_counts_the_figures_at_or_below_the_baseline():
    from service.tools.evaluate import best_effort_comparison

    def half(pm, pp, om, op):
        return {"scaled": {"position_error_mm": {"median": pm, "p95": pp},
                           "orientation_error_deg": {"median": om, "p95": op}}}

    summary = {"solvers": {"policy": half(0.17, 2.9, 1.3, 9.0), "dls": half(0.18, 2.7, 1.3, 9.6)}}
    text = best_effort_comparison(summary)
    assert "- policy: pos. median 0.17 vs 0.18 mm ✓; pos. p95 2.9 vs 2.7 mm ✗;" in text
    assert "orient. median 1.3 vs 1.3 ° ✓" in text and text.rstrip().endswith("(3 of 4)")
    assert best_effort_comparison({"solvers": {"dls": half(1, 1, 1, 1)}}) == ""
