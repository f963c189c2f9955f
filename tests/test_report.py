"""The report writer on constructed metrics: a self-contained HTML file, figures that
match their files, strict-JSON metrics, and figures that draw what they claim."""

import base64
import json
import re
from html.parser import HTMLParser

import cv2
import numpy as np
import pytest

from spherecat.report import figures
from spherecat.report.report import Figure, build_report, calibration_warnings, fmt, pm, write


class _Refs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.refs, self.tags = [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        for name, value in attrs:
            if name in ("src", "href", "srcset", "data", "poster", "action"):
                self.refs.append((tag, name, value))


def _doc():
    nan = float("nan")
    return {
        "schema": "spherecat.verify.validate/1",
        "scene": {"name": "toy", "file": "scenes/toy.toml", "seed": 1, "overrides": {"render.spp": 8}},
        "suite": None, "projector": "default", "calibrator": "default", "started": "2025-01-01T00:00:00",
        "timings_s": {"model_checks": 1.0, "render": 2.0, "total": 3.5},
        "metrics": {"calib.radius.abs_err_mm": 0.004, "calib.reproj.mean_px": 0.05, "detect.views_found": 2,
                    "detect.views_total": 3, "model.round_trip.max_px": 1e-12, "residuals.x_normality_p": nan},
        "truth": {"mirror": {"center": [0.0, 0.0, 300.0], "radius": 50.0}},
        "calibration": {"mirror": {"center": [0.01, -0.02, 300.03], "radius": 50.004},
                        "std": {"center": [0.01, 0.01, 0.02], "radius": 0.003}, "status": "converged",
                        "message": "ok", "nfev": 12, "n_points": 96, "n_views": 2, "time_s": 0.2,
                        "correlation_radius_center_distance": 0.99},
        "views": [{"id": "view_000", "found": True, "reason": None, "n_corners": 48, "corner_err_mean_px": 0.02,
                   "corner_err_max_px": 0.06, "reproj_mean_px": 0.04, "rot_err_deg": 0.01, "trans_err_mm": 0.05},
                  {"id": "view_001", "found": False, "reason": "board not found", "n_corners": 0}],
        "model_checks": {"round_trip": {"distance_mm": 400.0}},
        "residuals": {"normality": {"test": "Shapiro-Wilk", "statistic": 0.99, "p": 0.4, "n": 96}},
        "table1": {"this_run": [{"method": "analytic", "status": "converged", "nfev": 12, "cost": 1.0,
                                 "d_cost_rel": 0.0, "d_mirror_sigma": 0.0},
                                {"method": "2-point FD, dense", "status": "converged", "nfev": 14, "cost": 1.0,
                                 "d_cost_rel": 2e-13, "d_mirror_sigma": 4e-6}],
                   "benchmark": {"source": "reports/calibration/table1.json", "rows": [
                       {"method": "analytic", "solve_time_s": 0.1, "speedup": 1.0, "cost": 1.0},
                       {"method": "2-point FD, dense", "solve_time_s": 3.0, "speedup": 30.0, "cost": 1.0}]}},
        "benchmark": {"n": [10, 100], "series": {"FP": [1e-5, 5e-5], "BP": [1e-6, 4e-6]}, "source": "measured"},
        "central": {"sphere": {"reprojection": {"all": {"n": 96, "mean_px": 0.05, "max_px": 0.2, "rms_px": 0.06}}},
                    "central": {"reprojection": {"all": {"n": 96, "mean_px": 0.3, "max_px": 1.1, "rms_px": 0.4}},
                                "solver": "omnidir", "status": "ok", "xi": 1.2},
                    "sphere_ahead": True, "rms_ratio": 6.7},
        "checks": [{"metric": "calib.radius.abs_err_mm", "value": 0.004, "limit": "<= 0.02", "status": "ok"},
                   {"metric": "detect.views_missing", "value": 1, "limit": "<= 0", "status": "FAIL"}],
        "regression": {"baseline": "reports/toy/metrics.json",
                       "rows": [{"metric": "calib.reproj.mean_px", "baseline": 0.04, "value": 0.05, "change": 0.01,
                                 "allowed": 0.005, "status": "worse"}]},
        "passed": False,
    }


def _figures(rng):
    img = (rng.uniform(0, 255, (120, 160))).astype(np.uint8)
    det = np.array([[40.0, 40.0], [80.0, 50.0], [60.0, 90.0]])
    views = figures.views([img, img], [det, None], [det + 0.3, None], ["view_000", "view_001"])
    res = rng.normal(0, 0.05, (96, 2))
    resid = figures.residuals(res, {"test": "Shapiro-Wilk", "p": 0.4})
    board = np.array([[x * 12.0, y * 12.0, 0.0] for y in range(3) for x in range(4)])
    pose = (np.eye(3), np.array([0.0, 0.0, 150.0]))
    rig = figures.rig([0, 0, 300.0], 50.0, board, [pose], [pose], image_size=(160, 120),
                      K=[[200, 0, 79.5], [0, 200, 59.5], [0, 0, 1]])
    tp = figures.throughput({"n": [10, 100], "series": {"FP": [1e-5, 5e-5], "BP": [1e-6, 4e-6]}})
    return {name: Figure(name, f"Figure {name}", f"caption of {name}", data)
            for name, data in (("views", views), ("residuals", resid), ("rig", rig), ("throughput", tp))}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    figs = _figures(np.random.default_rng(0))
    doc = _doc()
    paths = write(out, build_report(doc, figs), doc)
    return out, paths, figs, doc


def test_html_is_self_contained(written):
    out, paths, figs, _ = written
    text = (out / "report.html").read_text()
    parser = _Refs()
    parser.feed(text)
    assert parser.refs, "the report should embed its figures"
    for tag, name, value in parser.refs:
        assert value.startswith("data:") or value.startswith("#"), (tag, name, value[:60])
    assert "script" not in parser.tags and "link" not in parser.tags and "iframe" not in parser.tags
    assert "url(" not in text and "@import" not in text
    # every figure is embedded, and the embedded bytes are the PNG files on disk
    embedded = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    assert len(embedded) == len(figs)
    on_disk = {(out / "figures" / f"{n}.png").read_bytes() for n in figs}
    assert {base64.b64decode(e) for e in embedded} == on_disk
    for data in on_disk:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape[0] > 100 and img.shape[1] > 100


def test_markdown_links_exist_and_tables_are_rectangular(written):
    out, *_ = written
    md = (out / "report.md").read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert len(links) == 4
    for link in links:
        assert (out / link).is_file()
    table = []
    for line in md.splitlines() + [""]:
        if line.startswith("|"):
            table.append(line)
        elif table:
            widths = {len(re.split(r"(?<!\\)\|", row.strip().strip("|"))) for row in table}
            assert len(widths) == 1, table
            table = []


def test_metrics_json_is_strict_and_keeps_the_numbers(written):
    out, _, _, doc = written

    def reject(name):
        raise AssertionError(f"non-strict JSON constant {name}")

    back = json.loads((out / "metrics.json").read_text(), parse_constant=reject)
    assert back["metrics"]["residuals.x_normality_p"] is None
    assert back["metrics"]["calib.radius.abs_err_mm"] == doc["metrics"]["calib.radius.abs_err_mm"]
    assert back["views"][1]["reason"] == "board not found"
    assert back["passed"] is False


def test_report_shows_failures_regression_and_central(written):
    out, *_ = written
    md = (out / "report.md").read_text()
    assert md.startswith("# spherecat validation: toy (FAIL)")
    assert "failed: detect.views_missing" in md
    assert "| calib.reproj.mean_px | 0.04 | 0.05 |" in md
    assert "| 2-point FD, dense | 3 | 30 | 1 |" in md  # the committed timings
    assert "| 2-point FD, dense | converged | 14 | 1 | 2.000e-13 | 4.000e-06 |" in md  # this run's optimum
    assert "Central baseline" in md and "| reprojection, all | 96 | 0.05 | 0.2 | 0.06 | 0.3 | 1.1 | 0.4 |" in md
    html = (out / "report.html").read_text()
    assert "<b>failed: detect.views_missing</b>" in html


def _near(img_rgb, color, tol=40):
    return np.all(np.abs(img_rgb.astype(int) - np.array(color)) < tol, axis=2).sum()


def test_views_figure_draws_detected_yellow_and_reprojected_red():
    img = np.full((100, 100), 128, np.uint8)
    pts = np.array([[30.0, 30.0], [70.0, 30.0], [50.0, 70.0]])
    def rgb(png):
        return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]

    both = rgb(figures.views([img], [pts], [pts + 2], ["v"]))
    none = rgb(figures.views([img], [None], [None], ["v"]))
    yellow, red = (255, 212, 0), (232, 20, 28)
    assert _near(both, yellow) > 20 and _near(both, red) > 20
    assert _near(none, yellow) == 0 and _near(none, red) == 0


def test_fmt():
    assert fmt(None) == "-" and fmt(True) == "yes" and fmt(float("nan")) == "nan"
    assert fmt(0.0123456) == "0.01235" and fmt(3.5e-13) == "3.500e-13" and fmt(7) == "7"


def test_estimates_carry_the_digits_their_std_warrants(written):
    """The summary used to round the radius 50.004 +- 0.003 to "50" (4 significant
    digits), so that the estimate looked equal to the truth."""
    assert pm(49.99612, 0.00834) == "49.9961 ± 0.0083"
    assert pm(284.29876, 0.0312) == "284.299 ± 0.031"
    assert pm(1234.4, 56.7) == "1234 ± 57" and pm(-1.9012, 0.0999) == "-1.901 ± 0.100"
    assert pm(0.5, None) == "0.5" and pm(3.0, float("nan")) == "3" and pm(300.0, 0.0) == "300"
    md = (written[0] / "report.md").read_text()
    assert "**50.0040 ± 0.0030 mm**" in md and "| radius (mm) | 50.0040 ± 0.0030 | 50 |" in md
    assert "300.030 ± 0.020" in md


def test_report_leads_with_the_verdict_and_pictures_and_ends_with_the_tables(written):
    md = (written[0] / "report.md").read_text()
    order = ["## Verdict", "**FAIL**", "## Mirror", "figures/views.png", "figures/residuals.png",
             "figures/rig.png", "## Views", "## Central baseline", "## Appendix: metric tables",
             "### Threshold checks", "### Model checks", "### Table 1", "### Timings"]
    at = [md.index(s) for s in order]
    assert at == sorted(at), list(zip(order, at))


def test_a_report_without_truth_leaves_the_truth_sections_out(tmp_path):
    doc = {key: value for key, value in _doc().items()
           if key not in ("truth", "metrics", "checks", "regression", "model_checks", "table1", "benchmark",
                          "timings_s", "scene", "passed")}
    doc["data"] = {"name": "photos", "dir": "photos", "calibration": "photos/calib.json"}
    doc["camera"] = {"width": 160, "height": 120, "K": [[200.123456, 0, 79.5], [0, 200.123456, 59.5], [0, 0, 1]],
                     "dist": [0.0, 0.0, 0.0, 0.0, 0.0], "source": "camera.json", "refined": []}
    figs = {k: v for k, v in _figures(np.random.default_rng(1)).items() if k != "throughput"}
    md = build_report(doc, figs).to_markdown()
    assert md.startswith("# spherecat calibration report: photos (converged)")
    for absent in ("| truth |", "Against the truth", "Threshold checks", "Model checks", "Table 1", "Timings", "PASS", "FAIL"):
        assert absent not in md, absent
    assert "| parameter | estimate ± std |" in md and "| fx | 200.123456 |" in md  # given, not rounded
    assert "from camera.json; held fixed" in md


def test_warnings_name_outliers_skipped_views_and_a_degenerate_radius():
    cal = {"status": "converged", "outliers": [["v1", 3, 0.4]], "skipped": [{"id": "v2", "reason": "blurred"}],
           "correlation_radius_center_distance": 0.99995}
    w = calibration_warnings(cal)
    assert len(w) == 3 and "1 corner rejected" in w[0] and "v2 (blurred)" in w[1] and "0.99995" in w[2]
    assert calibration_warnings({"status": "converged", "correlation_radius_center_distance": 0.99}) == []
    assert "did not converge" in calibration_warnings({"status": "at_bound", "message": "bound of r"})[0]


def test_full_view_figure_shows_the_whole_image_with_both_marks():
    """Figure 6 in full: the whole image (its aspect kept, not a crop around the board),
    detected corners yellow and re-projected ones red, in the palette PNG."""
    img = np.full((300, 400), 128, np.uint8)
    img[:, :200] = 40
    pts = np.array([[30.0, 30.0], [370.0, 270.0], [200.0, 150.0]])
    def rgb(png):
        return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]

    both = rgb(figures.view_full(img, pts, pts + 3, "v"))
    none = rgb(figures.view_full(img, None, None, "v"))
    yellow, red = (255, 212, 0), (232, 20, 28)
    assert _near(both, yellow, 10) > 20 and _near(both, red, 10) > 20
    assert _near(none, yellow, 10) == 0 and _near(none, red, 10) == 0
    h, w = none.shape[:2]
    image_h = h - round(0.5 * figures.DPI)  # the title strip above the image
    assert abs(w / image_h - 400 / 300) < 0.02
    # both halves of the image are in the figure (shown min..max): the left black, the right white
    row = none[h - image_h // 2]
    assert _near(row[None, 2:w // 2 - 2], (0, 0, 0), 3) == w // 2 - 4
    assert _near(row[None, w // 2 + 2:-2], (255, 255, 255), 6) == w - w // 2 - 4
