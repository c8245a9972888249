"""The clinician-readable report of a scan record: one self-contained HTML file.

Figures like the paper's Fig. 17 (radial force, r and ψ against θ, planned and measured),
thickness against θ, the fitted arcs with the surface points, a table like Table 4, the
screening line with what it rests on (the indentation's thickness against force, example
frames with the detected boundaries, site, depth, calibration, software version, and where the
protocol differs from the cut-off's) — and the paper's own numbers beside this scan's where they compare.
A record left ``running`` by a crash is shown as incomplete.
"""

from __future__ import annotations

import base64
import html
import io
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # no display: render to PNG in memory
import matplotlib.pyplot as plt

from imaging_host.record import ScanRecord, read_record
from shared_schema import messages as m
from shared_schema.atomic import write_bytes_atomic

# The paper's phantom results (Kim, Kim & Choi 2020, §3.2.2, Table 4): for side-by-side comparison.
PAPER_TABLE4 = {70: 27.62, 80: 26.72, 90: 24.72, 100: 24.84, 110: 26.05, 120: 26.08}
PAPER_THICKNESS = (26.01, 1.00)   # mean ± SD over operators and angles, mm
PAPER_FORCE_N = (2.51, 0.1)       # mean radial force and its band, N
PAPER_PSI_ERROR_DEG = 0.11        # mean |ψ_measured − ψ_calculated|

STATUS_TEXT = {
    m.RecordStatus.COMPLETE: ("Complete", "#1b7a35"),
    m.RecordStatus.ABORTED: ("Aborted", "#b3261e"),
    m.RecordStatus.RUNNING: ("Incomplete — the record was left running (the scan did not finish)", "#9a6700"),
    m.RecordStatus.INCOMPLETE: ("Incomplete — the record could not be written in full; the scan was aborted",
                                "#b3261e"),
    m.RecordStatus.INTERRUPTED: ("Interrupted — the imaging host ended while the scan ran", "#9a6700"),
}


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _sweep_rows(record: ScanRecord) -> list[m.ControlState]:
    return [c for c in record.control if c.phase is m.ScanPhase.SWEEP]


def _nan(v: float | None) -> float:
    return v if v is not None else math.nan


def _fig17(rows: Sequence[m.ControlState]) -> str | None:
    if not rows:
        return None
    theta = [r.measured.theta_deg for r in rows]
    fig, axes = plt.subplots(3, 1, figsize=(7.5, 8.0), sharex=True)
    axes[0].plot(theta, [_nan(r.force_comp_n) for r in rows], lw=1, label="measured (gravity-comp.)")
    axes[0].plot(theta, [_nan(r.force_ref_n) for r in rows], "k--", lw=1, label="reference")
    axes[0].set_ylabel("radial force (N)")
    axes[0].set_title("(a) radial force")
    axes[0].legend(loc="best", fontsize=8)
    axes[1].plot(theta, [r.measured.r_mm for r in rows], lw=1, label="r measured")
    axes[1].plot(theta, [r.planned.r_mm if r.planned else math.nan for r in rows], "--", lw=1, label="r planned")
    axes[1].set_ylabel("r (mm)")
    axes[1].set_title("(b) r")
    axes[1].legend(loc="best", fontsize=8)
    axes[2].plot(theta, [_nan(r.psi_ahrs_deg) for r in rows], lw=1, label="ψ measured (AHRS)")
    axes[2].plot(theta, [r.planned.psi_deg if r.planned else math.nan for r in rows], "--", lw=1,
                 label="ψ planned")
    axes[2].set_ylabel("ψ (deg)")
    axes[2].set_xlabel("θ (deg)")
    axes[2].set_title("(c) ψ")
    axes[2].legend(loc="best", fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    return _png(fig)


def _thickness_fig(record: ScanRecord) -> str | None:
    pts = [(f.pose.theta_deg, f.thickness.thickness_mm) for f in record.frames
           if f.pose is not None and f.thickness.accepted and f.thickness.thickness_mm is not None
           and f.phase is m.ScanPhase.SWEEP]
    if not pts:
        return None
    fig, ax = plt.subplots(figsize=(7.5, 3.2))
    ax.plot([p[0] for p in pts], [p[1] for p in pts], ".", ms=3, alpha=0.5, label="this scan, per frame")
    per_angle = record.summary.thickness.per_angle if record.summary else ()
    if per_angle:
        ax.plot([a.theta_deg for a in per_angle], [a.thickness_mm for a in per_angle], "o-", label="this scan, "
                "per 10° bin")
    ax.plot(list(PAPER_TABLE4), list(PAPER_TABLE4.values()), "s--", color="gray", label="paper Table 4 (phantom)")
    ax.set_xlabel("θ (deg)")
    ax.set_ylabel("muscle thickness (mm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _png(fig)


def _indentation_frames(record: ScanRecord) -> list[m.FrameLine]:
    return [f for f in record.frames if f.phase is m.ScanPhase.INDENTATION and f.force_n is not None
            and f.force_n > record.header.contact_force_n]


def _tmt_force_fig(record: ScanRecord) -> str | None:
    """Thickness against measured force over the indentation, the fit extrapolated to 0 N, the cut-off."""
    frames = _indentation_frames(record)
    pts = [(f.force_n, f.thickness.thickness_mm) for f in frames
           if f.force_n is not None and f.thickness.accepted and f.thickness.thickness_mm is not None]
    if not pts:
        return None
    sc = record.summary.screening if record.summary else None
    fig, ax = plt.subplots(figsize=(7.5, 3.4))
    ax.plot([p[0] for p in pts], [p[1] for p in pts], ".", ms=4, alpha=0.6, label="accepted frames")
    if sc is not None and sc.tmt_0n_mm is not None and sc.fit is not None and sc.fit.slope_mm_per_n is not None:
        f_hi = max(p[0] for p in pts)
        ax.plot([0.0, f_hi], [sc.tmt_0n_mm, sc.tmt_0n_mm + sc.fit.slope_mm_per_n * f_hi], "k-", lw=1,
                label=f"linear fit (RMS {_fmt(sc.fit.rms_mm)} mm)")
        ax.plot([0.0], [sc.tmt_0n_mm], "ko", label=f"at 0 N: {sc.tmt_0n_mm:.1f} mm")
    if sc is not None and sc.cutoff_mm is not None:
        ax.axhline(sc.cutoff_mm, color="#b3261e", ls="--", lw=1, label=f"cut-off {sc.cutoff_mm:g} mm")
    ax.set_xlim(left=0.0)
    ax.set_xlabel("radial force (N)")
    ax.set_ylabel("anterior TMT (mm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _png(fig)


def _example_frames_fig(record: ScanRecord) -> str | None:
    """The accepted indentation frames at the lowest and highest force, with the detected boundaries."""
    accepted = [f for f in _indentation_frames(record) if f.thickness.accepted]
    if not accepted:
        return None
    ordered = sorted(accepted, key=lambda f: f.force_n or 0.0)
    picks = [ordered[0]] if len(ordered) == 1 else [ordered[0], ordered[-1]]
    fig, axes = plt.subplots(1, len(picks), figsize=(3.8 * len(picks), 4.2), squeeze=False)
    for ax, line in zip(axes[0], picks, strict=True):
        try:
            img = record.frame_image(line)
        except Exception:  # a missing PNG: leave the panel empty, say so
            ax.set_title(f"frame {line.frame_seq}: image missing", fontsize=8)
            ax.axis("off")
            continue
        rows, cols = img.shape[:2]
        width = cols * line.lateral_spacing_mm
        ax.imshow(img, cmap="gray", vmin=0, vmax=255, extent=(-width / 2, width / 2, rows * line.axial_spacing_mm, 0))
        t = line.thickness
        for depth, colour, name in ((t.superficial_depth_mm, "#f9a825", "superficial"),
                                    (t.deep_depth_mm, "#29b6f6", "deep")):
            if depth is not None:
                ax.axhline(depth, color=colour, lw=1, label=f"{name} {depth:.1f} mm")
        ax.axvline(0.0, color="w", lw=0.5, ls=":")
        ax.set_title(f"frame {line.frame_seq}, {_fmt(line.force_n)} N: {_fmt(t.thickness_mm)} mm", fontsize=9)
        ax.set_xlabel("lateral (mm)")
        ax.set_ylabel("depth (mm)")
        ax.legend(fontsize=7, loc="lower right")
    return _png(fig)


def _screening_table(sc: m.Screening | None) -> str:
    """What the screening verdict rests on (schema 2 records; an older one has none of it)."""
    if sc is None or (sc.fit is None and sc.tmt_0n_mm is None):
        return ""
    fit, site = sc.fit, sc.site
    rows = [
        ("anterior TMT at 0 N (mm)", _fmt(sc.tmt_0n_mm)),
        (f"anterior TMT at F_ref {_fmt(sc.force_ref_n)} N (mm)", _fmt(sc.tmt_fref_mm)),
        ("rectus femoris / vastus intermedius at 0 N (mm)", f"{_fmt(sc.rf_mm)} / {_fmt(sc.vi_mm)}"),
        ("echo intensity (0–255, depends on gain)", _fmt(sc.echo_intensity, 1)),
        ("frames fitted / outliers left out / rejected",
         f"{fit.n_frames} / {fit.n_frames_outliers} / {fit.n_frames_rejected}" if fit else "—"),
        ("fit: slope (mm/N), RMS residual (mm)", f"{_fmt(fit.slope_mm_per_n)}, {_fmt(fit.rms_mm)}" if fit else "—"),
        ("fitted force range (N)", f"{_fmt(fit.force_min_n)} – {_fmt(fit.force_max_n)}" if fit else "—"),
        ("Eq. 20 stiffness (N/mm); TMT at 0 N along r (mm)",
         f"{_fmt(fit.stiffness_n_per_mm, 3)}; {_fmt(fit.tmt_0n_by_indentation_mm)}" if fit else "—"),
        ("leg; site", f"{_fmt(site.leg.value) if site else '—'}; anterior, "
                      f"Z {_fmt(site.z_mm if site else None, 1)} mm, θ {_fmt(site.theta_deg if site else None, 1)}°"),
        ("imaging depth (mm)", _fmt(site.imaging_depth_mm if site else None, 1)),
        ("target", _fmt(sc.target.value)),
        ("calibration", _fmt(f"{sc.calibration.id} of {sc.calibration.date}" if sc.calibration
                             else "none (uncalibrated: the robot description's nominal values)")),
        ("software version", _fmt(sc.software_version or "—")),
    ]
    body = "".join(f"<tr><th>{html.escape(k)}</th><td>{v}</td></tr>" for k, v in rows)
    diffs = "".join(f"<li>{html.escape(d)}</li>" for d in sc.protocol_differences)
    return (f"<table>{body}</table>"
            + (f"<p>Where this protocol differs from the cut-off's:</p><ul>{diffs}</ul>" if diffs else ""))


def _arcs_fig(summary: m.ScanSummary | None) -> str | None:
    slices = summary.slices if summary else ()
    if not any(s.arcs for s in slices):
        return None
    fig, ax = plt.subplots(figsize=(5.0, 4.5))
    for s in slices:
        for i, a in enumerate(s.arcs):
            t0, t1 = math.radians(a.from_deg), math.radians(a.to_deg)
            n = 60
            ts = [t0 + (t1 - t0) * k / (n - 1) for k in range(n)]
            ax.plot([a.center_x_mm + a.radius_mm * math.cos(t) for t in ts],
                    [a.center_y_mm + a.radius_mm * math.sin(t) for t in ts],
                    label=f"z {s.z_mm:.1f} mm, arc {i + 1}: R {a.radius_mm:.1f}")
    ax.plot([0], [0], "k+", ms=10)
    ax.set_aspect("equal")
    ax.set_xlabel("X (mm)")
    ax.set_ylabel("Y (mm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("surface arcs the scan was planned with (robot X-Y; + is O)")
    return _png(fig)


def _fmt(v: Any, digits: int = 2) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return html.escape(str(v))


def _table4(summary: m.ScanSummary | None) -> str:
    t = summary.thickness if summary else None
    per_angle = {round(a.theta_deg): a for a in (t.per_angle if t else ())}
    angles = sorted(set(per_angle) | set(PAPER_TABLE4))
    head = "".join(f"<th>{a}°</th>" for a in angles)
    ours = "".join(f"<td>{_fmt(per_angle[a].thickness_mm) if a in per_angle else '—'}</td>" for a in angles)
    counts = "".join(f"<td>{per_angle[a].n if a in per_angle else '—'}</td>" for a in angles)
    paper = "".join(f"<td>{_fmt(PAPER_TABLE4.get(a))}</td>" for a in angles)
    return (f"<table><tr><th>θ</th>{head}<th>mean</th><th>SD</th></tr>"
            f"<tr><td>this scan (mm)</td>{ours}<td>{_fmt(t.mean_mm if t else None)}</td>"
            f"<td>{_fmt(t.std_mm if t else None)}</td></tr>"
            f"<tr><td>frames</td>{counts}<td colspan=2>{t.n_frames_measured if t else 0} measured, "
            f"{t.n_frames_rejected if t else 0} rejected</td></tr>"
            f"<tr><td>paper Table 4 (mm)</td>{paper}<td>{PAPER_THICKNESS[0]:.2f}</td><td>{PAPER_THICKNESS[1]:.2f}</td>"
            "</tr></table>")


def render_report(record: ScanRecord) -> str:
    """The report of ``record`` as one HTML document (figures embedded as PNG data URIs)."""
    h, s = record.header, record.summary
    status = record.status
    label, colour = STATUS_TEXT[status]
    when = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(h.started_ns / 1e9)) if h.started_ns else "unknown"
    screening = s.screening if s else None
    force = s.force if s else None
    psi = s.psi_tracking_error_deg if s else None
    settings = h.settings
    figs = [("Anterior TMT against force (the screening indentation)", _tmt_force_fig(record)),
            ("Indentation frames with the detected boundaries", _example_frames_fig(record)),
            ("Force, r and ψ against θ (like the paper's Fig. 17)", _fig17(_sweep_rows(record))),
            ("Muscle thickness against θ", _thickness_fig(record)),
            ("Surface arcs", _arcs_fig(s))]
    fig_html = "".join(f"<h2>{html.escape(t)}</h2><img src='{src}' alt='{html.escape(t)}'>" for t, src in figs if src)
    missing = [t for t, src in figs if not src]
    reason_text = s.reason if s else h.reason
    reason = f" — {html.escape(reason_text)}" if reason_text else ""
    truncated = (f"<p class=warn>{record.truncated_lines} partly written line(s) were skipped.</p>"
                 if record.truncated_lines else "")
    return f"""<!doctype html><html lang=en><head><meta charset=utf-8>
<title>sarcoscan report {html.escape(h.scan_id)}</title>
<style>body{{font-family:sans-serif;max-width:900px;margin:2em auto;color:#222}}
table{{border-collapse:collapse;margin:1em 0}}td,th{{border:1px solid #bbb;padding:3px 7px;text-align:right}}
.status{{color:#fff;background:{colour};padding:4px 10px;border-radius:4px;display:inline-block}}
.verdict{{border-left:5px solid #555;padding:6px 12px;background:#f4f4f4}} .warn{{color:#9a6700}}
img{{max-width:100%}}</style></head><body>
<h1>Thigh muscle ultrasound scan</h1>
<p class=status>{html.escape(label)}{reason}</p>
<table>
<tr><th>scan id</th><td>{_fmt(h.scan_id)}</td><th>date</th><td>{when}</td></tr>
<tr><th>subject (pseudonym)</th><td>{_fmt(h.subject_id or '—')}</td>
<th>sex</th><td>{_fmt(h.sex.value)}</td></tr>
<tr><th>phantom</th><td>{_fmt(h.phantom or '—')}</td><th>slices (Z, mm)</th>
<td>{_fmt(', '.join(str(z) for z in settings.z_mm) if settings else '—')}</td></tr>
<tr><th>θ range</th><td>{_fmt(settings.theta_from_deg if settings else None)}° → \
{_fmt(settings.theta_to_deg if settings else None)}°</td>
<th>δθ / F_ref</th><td>{_fmt(settings.dtheta_deg if settings else None)}° / \
{_fmt(settings.force_ref_n if settings else None)} N</td></tr>
</table>
<h2>Screening</h2>
<p class=verdict>{_fmt(screening.text if screening else 'No screening result (scan incomplete).')}</p>
<p><small>Criterion: {_fmt((screening.citation or screening.criterion) if screening else None)}</small></p>
{_screening_table(screening)}
<h2>Muscle thickness over the sweep, compressed at F_ref (like the paper's Table 4)</h2>{_table4(s)}
<h2>Scan quality</h2>
<table><tr><th></th><th>this scan</th><th>paper (phantom)</th></tr>
<tr><td>radial force mean ± SD (N)</td><td>{_fmt(force.mean_n if force else None)} ± \
{_fmt(force.std_n if force else None)}
 (max {_fmt(force.max_n if force else None)})</td><td>{PAPER_FORCE_N[0]:.2f} ± {PAPER_FORCE_N[1]:.1f}</td></tr>
<tr><td>ψ tracking error mean / max (deg)</td><td>{_fmt(psi.mean if psi else None)} / \
{_fmt(psi.max if psi else None)}</td>
<td>{PAPER_PSI_ERROR_DEG:.2f} (mean)</td></tr></table>
{truncated}{fig_html}
{"<p class=warn>Not available for this record: " + html.escape(", ".join(missing)) + ".</p>" if missing else ""}
<p><small>sarcoscan — a research rig. This report is a screening indication, not a diagnosis.</small></p>
</body></html>
"""


def write_report(record_dir: str | Path) -> Path:
    """Render and write ``report.html`` into the record folder; returns its path."""
    record = read_record(record_dir)
    out = record.path / "report.html"
    write_bytes_atomic(out, render_report(record).encode("utf-8"))
    return out
