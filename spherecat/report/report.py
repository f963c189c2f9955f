"""Validation reports: ``report.md``, a self-contained ``report.html``, ``metrics.json``.

A report is a list of blocks (headings, paragraphs, tables, figures) rendered twice:
to Markdown, with the figures as PNG files under ``figures/``, and to one HTML file
that embeds the same PNGs as base64 ``data:`` URIs, so that it opens in a browser
straight from disk, without a server or network (no external ``src``/``href``).

``metrics.json`` is the machine-readable run record; its schema is in
``docs/validation.md``. It is strict JSON: non-finite numbers are written as ``null``.
"""

from __future__ import annotations

import base64
import html
import math
from dataclasses import dataclass, field
from pathlib import Path

from spherecat.io.atomic import write_bytes, write_json


@dataclass(frozen=True)
class Figure:
    """One PNG figure: ``name`` is its file stem under ``figures/``."""

    name: str
    title: str
    caption: str
    png: bytes


@dataclass
class Report:
    """An ordered list of blocks; build it with the ``add_*`` methods."""

    title: str
    blocks: list = field(default_factory=list)

    def heading(self, text: str, level: int = 2) -> None:
        self.blocks.append(("heading", level, text))

    def paragraph(self, text: str) -> None:
        self.blocks.append(("paragraph", text))

    def table(self, header: list[str], rows: list[list], align: str | None = None) -> None:
        """``align``: one character per column, "l" or "r" (default: numbers right)."""
        self.blocks.append(("table", list(header), [list(r) for r in rows], align))

    def figure(self, fig: Figure) -> None:
        self.blocks.append(("figure", fig))

    def figures(self) -> list[Figure]:
        return [b[1] for b in self.blocks if b[0] == "figure"]

    def to_markdown(self, figure_dir: str = "figures") -> str:
        out = [f"# {self.title}", ""]
        for block in self.blocks:
            kind = block[0]
            if kind == "heading":
                out += ["#" * block[1] + " " + block[2], ""]
            elif kind == "paragraph":
                out += [block[1], ""]
            elif kind == "table":
                _, header, rows, align = block
                align = align or _default_align(rows, len(header))
                out.append("| " + " | ".join(_md_cell(h) for h in header) + " |")
                out.append("|" + "|".join("---:" if a == "r" else "---" for a in align) + "|")
                for row in rows:
                    out.append("| " + " | ".join(_md_cell(fmt(v)) for v in row) + " |")
                out.append("")
            elif kind == "figure":
                fig = block[1]
                out += [f"**{fig.title}**", "", f"![{fig.title}]({figure_dir}/{fig.name}.png)", "",
                        f"*{fig.caption}*", ""]
        return "\n".join(out).rstrip() + "\n"

    def to_html(self) -> str:
        body = [f"<h1>{_esc(self.title)}</h1>"]
        for block in self.blocks:
            kind = block[0]
            if kind == "heading":
                level = min(block[1], 6)
                body.append(f"<h{level}>{_esc(block[2])}</h{level}>")
            elif kind == "paragraph":
                body.append(f"<p>{_inline(block[1])}</p>")
            elif kind == "table":
                _, header, rows, align = block
                align = align or _default_align(rows, len(header))
                cells = "".join(f"<th>{_inline(h)}</th>" for h in header)
                lines = [f"<table><thead><tr>{cells}</tr></thead><tbody>"]
                for row in rows:
                    tds = "".join(
                        f'<td class="{"num" if a == "r" else "txt"}">{_inline(fmt(v))}</td>'
                        for v, a in zip(row, align)
                    )
                    lines.append(f"<tr>{tds}</tr>")
                lines.append("</tbody></table>")
                body.append("\n".join(lines))
            elif kind == "figure":
                fig = block[1]
                data = base64.b64encode(fig.png).decode("ascii")
                body.append(
                    f'<figure id="{_esc(fig.name)}"><img alt="{_esc(fig.title)}" '
                    f'src="data:image/png;base64,{data}">'
                    f"<figcaption><b>{_esc(fig.title)}.</b> {_inline(fig.caption)}</figcaption></figure>"
                )
        return (
            "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{_esc(self.title)}</title><style>{_CSS}</style></head><body>\n"
            + "\n".join(body)
            + "\n</body></html>\n"
        )


def write(out_dir: str | Path, report: Report, doc: dict, stem: str = "report",
          json_name: str = "metrics.json") -> dict[str, Path]:
    """Write ``<stem>.md``, ``<stem>.html``, ``doc`` as ``json_name`` and ``figures/*.png``.

    Every file is written atomically (temp file + rename). Returns the written paths.
    """
    out_dir = Path(out_dir)
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    for fig in report.figures():
        paths[fig.name] = fig_dir / f"{fig.name}.png"
        write_bytes(paths[fig.name], fig.png)
    paths["json"] = out_dir / json_name
    write_json(paths["json"], doc)
    paths["markdown"] = out_dir / f"{stem}.md"
    write_bytes(paths["markdown"], report.to_markdown().encode("utf-8"))
    paths["html"] = out_dir / f"{stem}.html"
    write_bytes(paths["html"], report.to_html().encode("utf-8"))
    return paths


def fmt(v) -> str:
    """Format one table cell: floats to 4 significant digits, None as a dash."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        if v == 0:
            return "0"
        if 1e-3 <= abs(v) < 1e5:
            return f"{v:.4g}"
        return f"{v:.3e}"
    if hasattr(v, "item"):
        return fmt(v.item())
    return str(v)


def _default_align(rows, n) -> str:
    def numeric(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) or v is None

    return "".join(
        "r" if rows and all(numeric(r[i]) for r in rows if i < len(r)) else "l" for i in range(n)
    )


def _md_cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _esc(text: str) -> str:
    return html.escape(str(text), quote=True)


def _inline(text: str) -> str:
    """Escape, then render the two bits of inline Markdown the report uses: `code` and
    **bold**."""
    parts = _esc(text).split("`")
    for i in range(1, len(parts), 2):
        parts[i] = f"<code>{parts[i]}</code>"
    s = "".join(parts)
    bold = s.split("**")
    for i in range(1, len(bold), 2):
        bold[i] = f"<b>{bold[i]}</b>"
    return "".join(bold)


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;max-width:1100px;
margin:2em auto;padding:0 1em;color:#222;line-height:1.45}
table{border-collapse:collapse;margin:0.8em 0;font-size:0.92em}
th,td{border:1px solid #ccc;padding:0.25em 0.6em}th{background:#f3f3f3}
td.num{text-align:right;font-variant-numeric:tabular-nums}
figure{margin:1.2em 0}figure img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:0.9em;color:#444;margin-top:0.3em}
code{background:#f5f5f5;padding:0 0.2em}
h1{border-bottom:2px solid #444}h2{border-bottom:1px solid #ccc;margin-top:1.6em}
"""


# --------------------------------------------------------------------------- validation report


#: Table 1's columns in the report: the committed benchmark's rows
#: (benchmarks/bench_calibration.py's ``table1``) and this run's agreement check
#: (spherecat.verify.validate.jacobian_agreement).
TABLE1_COLUMNS = ("method", "status", "solve_time_s", "speedup", "nfev", "n_residual_calls", "cost", "d_cost_rel",
                  "rms_px", "max_px", "min_px", "d_radius")
AGREEMENT_COLUMNS = ("method", "status", "nfev", "cost", "d_cost_rel", "radius", "d_mirror_sigma")


def validation_report(doc: dict, figures: dict[str, Figure]) -> Report:
    """Lay out a validation run (``doc``: the metrics.json document, see
    docs/validation.md) with its figures (by name: views, residuals, rig, throughput,
    central) as a :class:`Report`, one section function each."""
    scene = doc.get("scene", {})
    rep = Report(f"spherecat validation: {scene.get('name', '?')} ({'PASS' if doc.get('passed') else 'FAIL'})")
    for section in (_intro_section, _summary_section, _checks_section, _regression_section, _model_section,
                    _chain_section, _table1_section, _throughput_section, _baseline_section, _timings_section):
        section(rep, doc, figures)
    return rep


def _intro_section(rep: Report, doc: dict, figures: dict) -> None:
    scene = doc.get("scene", {})
    total = doc.get("timings_s", {}).get("total")
    rep.paragraph(
        f"Scene `{scene.get('file', '?')}` (seed {scene.get('seed', '?')})"
        + (f", overrides `{_kv(scene.get('overrides'))}`" if scene.get("overrides") else "")
        + (f"; suite `{doc['suite']}`" if doc.get("suite") else "")
        + f"; projector `{doc.get('projector', 'default')}`, calibrator `{doc.get('calibrator', 'default')}`."
        + f" Run {doc.get('started', '?')}" + (f", {fmt(float(total))} s in all." if total is not None else ".")
    )


def _mirror_rows(cal: dict, truth: dict) -> list[list]:
    if not (cal.get("mirror") and truth.get("mirror")):
        return []
    rows = []
    names = ("radius (mm)", "centre x (mm)", "centre y (mm)", "centre z (mm)")
    tv = [truth["mirror"]["radius"], *truth["mirror"]["center"]]
    ev = [cal["mirror"]["radius"], *cal["mirror"]["center"]]
    sv = [cal.get("std", {}).get("radius"), *(cal.get("std", {}).get("center") or [None] * 3)]
    for name, t, e, s in zip(names, tv, ev, sv):
        err = None if e is None or t is None else e - t
        rows.append([name, t, e, s, err, None if err is None or not s else abs(err) / s])
    return rows


def _summary_section(rep: Report, doc: dict, figures: dict) -> None:
    m = doc.get("metrics", {})
    rep.heading("Summary")
    rep.table(["mirror parameter", "truth", "estimate", "std", "error", "|error| / std"],
              _mirror_rows(doc.get("calibration", {}), doc.get("truth", {})))
    rep.table(["headline", "value"], [
        ["views found", f"{_i(m.get('detect.views_found'))} / {_i(m.get('detect.views_total'))}"],
        ["detected vs true corners, mean / max (px)",
         f"{fmt(m.get('detect.corner_err.mean_px'))} / {fmt(m.get('detect.corner_err.max_px'))}"],
        ["reprojection, mean / RMS / max (px)",
         " / ".join(fmt(m.get(f"calib.reproj.{k}_px")) for k in ("mean", "rms", "max"))],
        ["radius error (mm, sigma)", f"{fmt(m.get('calib.radius.err_mm'))}, {fmt(m.get('calib.radius.err_sigma'))}"],
        ["centre error (mm, Mahalanobis of the 4 mirror parameters)",
         f"{fmt(m.get('calib.center.err_mm'))}, {fmt(m.get('calib.mirror.mahalanobis'))}"],
        ["pose error, max rotation (deg) / translation (mm)",
         f"{fmt(m.get('pose.rot_err.max_deg'))} / {fmt(m.get('pose.trans_err.max_mm'))}"],
        ["FP round trip, mean / max (px)",
         f"{fmt(m.get('model.round_trip.mean_px'))} / {fmt(m.get('model.round_trip.max_px'))}"],
    ], align="lr")


def _checks_section(rep: Report, doc: dict, figures: dict) -> None:
    checks = doc.get("checks", [])
    failed = [c for c in checks if c["status"] in ("FAIL", "MISSING")]
    rep.heading("Threshold checks")
    rep.paragraph(f"{len(checks) - len(failed)} of {len(checks)} checks pass"
                  + (f"; **failed: {', '.join(c['metric'] for c in failed)}**." if failed else "."))
    rep.table(["metric", "value", "limit", "status"],
              [[c["metric"], c["value"], c["limit"], c["status"]] for c in checks], align="lrll")


def _regression_section(rep: Report, doc: dict, figures: dict) -> None:
    reg = doc.get("regression")
    if not reg:
        return
    bad = [r for r in reg["rows"] if r["status"] in ("worse", "missing")]
    rep.heading("Regression against the baseline")
    rep.paragraph(f"Baseline `{reg['baseline']}`: " + (f"**{len(bad)} metrics worse than allowed.**" if bad
                                                       else "no metric worse than its tolerance."))
    rep.table(["metric", "baseline", "this run", "worse by", "allowed", "status"],
              [[r["metric"], r["baseline"], r["value"], r["change"], r["allowed"], r["status"]] for r in reg["rows"]],
              align="lrrrrl")


def _model_section(rep: Report, doc: dict, figures: dict) -> None:
    mc = doc.get("model_checks", {})
    rep.heading("1. Model checks")
    rep.paragraph(
        "Back-projection of every pixel centre, a point "
        f"{fmt(mc.get('round_trip', {}).get('distance_mm'))} mm along each reflected ray, and its forward "
        "projection (the paper's Section 5); FP against the independent brute force "
        "(`spherecat.model.reference`, Fermat's principle in mpmath) on a sample, and on a sample of the "
        "rendered true corners (`model.truth_fp.*`); points hidden behind the mirror and inside it, which must "
        "come out invalid; the analytic Jacobians against finite differences."
    )
    rep.table(["metric", "value"], [[k, v] for k, v in doc.get("metrics", {}).items() if k.startswith("model.")],
              align="lr")


def _chain_section(rep: Report, doc: dict, figures: dict) -> None:
    cal = doc.get("calibration", {})
    rep.heading("2. Detection, calibration and poses")
    rep.paragraph(f"Calibration status `{cal.get('status', '?')}`: {cal.get('message', '')} "
                  f"{_i(cal.get('n_points'))} corners in {_i(cal.get('n_views'))} views, {_i(cal.get('nfev'))} "
                  f"evaluations, {fmt(cal.get('time_s'))} s; corr(radius, |centre|) = "
                  f"{fmt(cal.get('correlation_radius_center_distance'))}.")
    rep.table(["view", "found", "reason", "corners", "corner err mean (px)", "corner err max (px)",
               "reproj mean (px)", "rotation err (deg)", "translation err (mm)", "translation err (max sigma)"],
              [[v["id"], v["found"], v.get("reason") or "", v.get("n_corners"), v.get("corner_err_mean_px"),
                v.get("corner_err_max_px"), v.get("reproj_mean_px"), v.get("rot_err_deg"), v.get("trans_err_mm"),
                v.get("trans_err_sigma")] for v in doc.get("views", [])], align="lllrrrrrrr")
    for name in ("views", "residuals", "rig"):
        if name in figures:
            rep.figure(figures[name])
    res = doc.get("residuals", {})
    if res.get("normality"):
        nt = res["normality"]
        rep.paragraph(f"Normality of the x errors ({nt.get('test')}, n = {_i(nt.get('n'))}): statistic "
                      f"{fmt(nt.get('statistic'))}, p = {fmt(nt.get('p'))}. x errors: mean "
                      f"{fmt(res.get('x_mean_px'))} px, sd {fmt(res.get('x_std_px'))} px; y errors: mean "
                      f"{fmt(res.get('y_mean_px'))} px, sd {fmt(res.get('y_std_px'))} px.")


def _table1_section(rep: Report, doc: dict, figures: dict) -> None:
    t1 = doc.get("table1")
    if not t1:
        return
    rep.heading("3. Table 1: analytic Jacobian against finite differences")
    rep.paragraph("This run's detections, calibrated from one start with the analytic Jacobian and with dense "
                  "2-point finite differences: both must reach the same optimum (d_cost_rel: relative difference "
                  "of the final cost; d_mirror_sigma: largest difference of a mirror parameter in the analytic "
                  "fit's std). Deterministic; nothing here is timed.")
    columns = [c for c in AGREEMENT_COLUMNS if any(c in r for r in t1["this_run"])]
    rep.table(columns, [[r.get(c) for c in columns] for r in t1["this_run"]])
    bench = t1.get("benchmark")
    if bench:
        rep.paragraph(f"Timings: the committed benchmark, {bench['source']}; speedup: the method's solve time "
                      "over the analytic one's. Reported, never a pass/fail criterion.")
        columns = [c for c in TABLE1_COLUMNS if any(c in r for r in bench["rows"])]
        rep.table(columns, [[r.get(c) for c in columns] for r in bench["rows"]])


def _throughput_section(rep: Report, doc: dict, figures: dict) -> None:
    bench = doc.get("benchmark") or {}
    if "throughput" not in figures and not bench:
        return
    rep.heading("4. Projection throughput (Figure 4)")
    if bench.get("source"):
        rep.paragraph(f"Source: {bench['source']}.")
    if bench.get("n"):
        header = ["n"] + [f"{k} (points/s)" for k in bench["series"]]
        rep.table(header, [[n] + [n / s[i] if s[i] and math.isfinite(s[i]) else None for s in bench["series"].values()]
                           for i, n in enumerate(bench["n"])])
    if "throughput" in figures:
        rep.figure(figures["throughput"])


def _baseline_section(rep: Report, doc: dict, figures: dict) -> None:
    if not doc.get("central"):
        return
    rep.heading("5. Central baseline: Mei unified model against the sphere model")
    _central_section(rep, doc["central"])
    if "central" in figures:
        rep.figure(figures["central"])


def _timings_section(rep: Report, doc: dict, figures: dict) -> None:
    rep.heading("Timings")
    rep.table(["step", "seconds"], [[k, v] for k, v in doc.get("timings_s", {}).items()], align="lr")
    render = doc.get("render")
    if render:
        rep.paragraph(f"Renders ({render.get('variant')}): {_i(render.get('views_rendered'))} views rendered in this "
                      f"run, {_i(render.get('views_reused'))} reused from an earlier one; rendering every view took "
                      f"{fmt(render.get('view_time_s'))} s when it was rendered.")
    host = doc.get("host", {})
    if host:
        rep.paragraph("Host: " + ", ".join(f"{k} {v}" for k, v in host.items() if not isinstance(v, dict))
                      + ". Versions: " + ", ".join(f"{k} {v}" for k, v in host.get("versions", {}).items()) + ".")


def _central_section(rep: Report, central: dict) -> None:
    """The layout of :func:`spherecat.baseline.evaluate.metrics_dict`'s dict: one row per data set and
    mirror region, the two models' errors side by side."""
    if "sphere" not in central or "central" not in central:
        rep.paragraph(str(central.get("message", "The central baseline did not run.")))
        return
    c = central["central"]
    rep.paragraph(
        f"Central fit: solver `{c.get('solver')}`, status `{c.get('status')}`, xi = {fmt(c.get('xi'))}, "
        f"{_i(c.get('views_used'))} of {_i(c.get('views_total'))} views; {c.get('message', '')} "
        f"Sphere model ahead: **{'yes' if central.get('sphere_ahead') else 'no'}** (central RMS / sphere RMS = "
        f"{fmt(central.get('rms_ratio'))}). Regions: the radial fraction of the mirror image below "
        f"{fmt(central.get('rim_fraction'))} is the centre, the rest the rim; held-out points: in-plane square "
        f"centres and edge mid-points, and the corners lifted {fmt(central.get('off_plane_mm'))} mm off the board."
    )
    sets = [("reprojection", lambda m: m.get("reprojection", {}))]
    for name in central["sphere"].get("heldout", {}):
        sets.append((f"held-out {name.replace('_', '-')}", lambda m, name=name: m.get("heldout", {}).get(name, {})))
    rows = []
    for label, get in sets:
        for region in ("all", "centre", "rim"):
            s_, c_ = get(central["sphere"]).get(region, {}), get(central["central"]).get(region, {})
            rows.append([f"{label}, {region}", s_.get("n"), s_.get("mean_px"), s_.get("max_px"), s_.get("rms_px"),
                         c_.get("mean_px"), c_.get("max_px"), c_.get("rms_px")])
    rep.table(["points", "n", "sphere mean (px)", "sphere max", "sphere RMS", "central mean (px)", "central max",
               "central RMS"], rows, align="lrrrrrrr")


def _kv(d) -> str:
    return ", ".join(f"{k}={v}" for k, v in (d or {}).items())


def _i(v) -> str:
    return "-" if v is None else str(int(v)) if isinstance(v, (int, float)) and math.isfinite(v) else str(v)
