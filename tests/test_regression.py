"""Regression comparison against constructed baselines: direction, tolerance, missing
and new metrics, the table, and reading stored runs."""

import json
import math

import pytest

from spherecat.verify.regression import Tolerance, check_regression, load_baseline, parse_tolerances, regression_table


def _status(rows):
    return {r.metric: r.status for r in rows}


def test_worse_beyond_tolerance_fails_within_passes():
    tol = {"err": Tolerance("lower", atol=0.005, rtol=0.0)}
    base = {"err": 0.010}
    assert _status(check_regression({"err": 0.0149}, base, tol)) == {"err": "ok"}
    assert _status(check_regression({"err": 0.0151}, base, tol)) == {"err": "worse"}
    # getting better is never a failure, however large the change
    assert _status(check_regression({"err": 0.0}, base, tol)) == {"err": "ok"}


def test_relative_tolerance_scales_with_the_baseline():
    tol = {"err": Tolerance("lower", atol=0.0, rtol=0.5)}
    assert _status(check_regression({"err": 1.49}, {"err": 1.0}, tol)) == {"err": "ok"}
    assert _status(check_regression({"err": 1.51}, {"err": 1.0}, tol)) == {"err": "worse"}
    row = check_regression({"err": 1.51}, {"err": 1.0}, tol)[0]
    assert row.allowed == pytest.approx(0.5)
    assert row.change == pytest.approx(0.51)


def test_higher_is_better_direction():
    tol = {"found": Tolerance("higher")}
    assert _status(check_regression({"found": 14}, {"found": 15}, tol)) == {"found": "worse"}
    assert _status(check_regression({"found": 15}, {"found": 15}, tol)) == {"found": "ok"}
    assert _status(check_regression({"found": 16}, {"found": 15}, tol)) == {"found": "ok"}


def test_missing_new_absent_and_nan():
    tol = {k: Tolerance("lower", atol=1.0) for k in ("gone", "added", "neither", "nan")}
    rows = check_regression({"added": 1.0, "nan": math.nan}, {"gone": 1.0, "nan": 0.0}, tol)
    st = _status(rows)
    assert st == {"gone": "missing", "added": "new", "neither": "absent", "nan": "worse"}
    assert [r.metric for r in rows if r.failed] == ["gone", "nan"]


def test_table_lists_every_guarded_metric_and_marks_failures():
    tol = {"a": Tolerance("lower"), "b": Tolerance("lower")}
    rows = check_regression({"a": 1.0, "b": 3.0}, {"a": 1.0, "b": 2.0}, tol)
    text = regression_table(rows)
    lines = text.splitlines()
    assert lines[0].startswith("| metric | baseline | this run")
    assert any(line.startswith("| b |") and "WORSE" in line for line in lines)
    assert any(line.startswith("| a |") and line.rstrip().endswith("ok |") for line in lines)
    only = regression_table(rows, only_failed=True)
    assert "| a |" not in only and "| b |" in only


def test_parse_tolerances_rejects_bad_entries():
    good = parse_tolerances({"x": {"better": "higher", "atol": 1, "rtol": 0.1}})
    assert good["x"] == Tolerance("higher", 1, 0.1)
    for bad, word in (({"x": {"better": "up"}}, "better"), ({"x": {"atol": -1}}, "atol"),
                      ({"x": {"tol": 1}}, "unknown"), ({"x": 3}, "table")):
        with pytest.raises(ValueError, match=word) as info:
            parse_tolerances(bad, "thresholds.toml: regression")
        assert "'x'" in str(info.value)


def test_load_baseline_from_file_or_folder(tmp_path):
    doc = {"schema": "spherecat.verify.validate/1", "metrics": {"a": 1.5, "b": None, "c": 2}}
    (tmp_path / "metrics.json").write_text(json.dumps(doc))
    assert load_baseline(tmp_path) == {"a": 1.5, "c": 2}
    assert load_baseline(tmp_path / "metrics.json") == {"a": 1.5, "c": 2}
    with pytest.raises(ValueError, match="no such file"):
        load_baseline(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_baseline(tmp_path / "bad.json")
    (tmp_path / "other.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="no 'metrics' table"):
        load_baseline(tmp_path / "other.json")
