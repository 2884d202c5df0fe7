"""The mismatch study (issue #12): violations grow with tau without a margin; the
horizon-aware margin of robust_margin removes them (cruise control, actuator gain 0.8)."""

from __future__ import annotations

import pytest

import delayshield as ds
from delayshield.experiments.studies import MISMATCH_CASES, case_margins, run_study


def test_horizon_aware_margin_closes_the_violations_that_grow_with_tau(tmp_path):
    result = run_study("mismatch", tmp_path, rollouts=3, workers=0, taus=(0, 3, 6),
                       cases=("cruise",))
    rows = {(r["params"]["rule"], r["tau"]): r for r in result.rows}
    none = [rows["none", t]["min_h"] for t in (0, 3, 6)]
    assert none[0] < 0 and none[2] < none[1] < none[0]  # violations grow with the delay
    assert all(rows["none", t]["safety_rate"] == 0.0 for t in (0, 3, 6))
    for t in (0, 3, 6):
        horizon = rows["horizon", t]
        assert horizon["safety_rate"] == 1.0 and horizon["feasibility_rate"] == 1.0
        assert horizon["min_h"] >= 0.0
    margins = [rows["horizon", t]["params"]["margin"] for t in (0, 3, 6)]
    assert margins[0] == rows["constant", 6]["params"]["margin"]  # the delay-free margin
    assert margins[0] < margins[1] < margins[2]
    assert (tmp_path / "study.json").exists() and (tmp_path / "safety_vs_tau_cruise.png").exists()


def test_case_margins_grow_with_tau_and_w_is_the_plants_error():
    w, margins = case_margins("cruise", (0, 1, 4))
    # the plant's actuator gain is 0.8: |dv| = T * 0.2 * |a| <= 0.1 * 0.2 * 6
    assert w == pytest.approx(0.12, rel=0.02)
    assert margins["none"] == {0: 0.0, 1: 0.0, 4: 0.0}
    assert margins["constant"][4] == margins["horizon"][0]
    assert margins["horizon"][0] < margins["horizon"][1] < margins["horizon"][4]


def test_mismatch_study_refuses_unknown_cases(tmp_path):
    assert set(MISMATCH_CASES) == {"unicycle", "cruise", "pendulum"}
    with pytest.raises(ds.InvalidInputError, match="unknown case"):
        run_study("mismatch", tmp_path, rollouts=1, workers=0, cases=("boat",))
