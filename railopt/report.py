"""Figures (PNG, matplotlib Agg) and the Markdown report of an assessment."""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import partial
from pathlib import Path

import numpy as np

from .vehicles import LOCAL

#: Titles sit at the top of their axes (``axes.titley``): matplotlib otherwise measures
#: every axis's tick labels to lift them (about 0.1 s of a report's nine figures).
TITLE_RC = {"axes.titley": 1.0}
#: zlib level of the PNGs: 1 encodes them in 60 % of the time of PIL's default 6, for
#: files 10-20 % larger (docs/network.md, "Cost of a batch").
PNG_COMPRESS = 1
#: Margins of every figure, inches (left, right, bottom, top; the vertical gap between
#: stacked axes): fixed, as matplotlib's tight layout measures every label and took a
#: third of an assessment's figure time (docs/network.md, "Cost of a batch").
MARGINS_IN = (0.85, 0.2, 0.55, 0.4, 0.45)


def _save(fig, path: Path) -> Path:
    """Lay out (:data:`MARGINS_IN`), write (120 dpi) and close a figure; its path."""
    w, h = fig.get_size_inches()
    left, right, bottom, top, gap = MARGINS_IN
    specs = [ax.get_subplotspec() for ax in fig.axes]
    rows = max((s.get_geometry()[0] for s in specs if s is not None), default=1)
    axes_h = (h - bottom - top - (rows - 1) * gap) / rows  # inches, each row of axes
    fig.subplots_adjust(
        left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h, hspace=gap / axes_h
    )
    fig.savefig(path, dpi=120, pil_kwargs={"compress_level": PNG_COMPRESS})
    _plt().close(fig)
    return path


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def fig_mean_il(entries: Sequence[tuple], path: Path, title="Mean fundamental MR-IL") -> Path:
    """Mean MR-IL per batch (paper Figure 8).

    ``entries``: (label, x in m, J⁰ in m/N[, J⁰_true]) per batch.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    for e in entries:
        label, x, j = e[:3]
        (line,) = ax.plot(x, np.asarray(j) * 1e9, label=label)
        if len(e) > 3 and e[3] is not None:
            ax.plot(x, np.asarray(e[3]) * 1e9, "--", color=line.get_color(), lw=0.8)
    ax.set_xlabel("position on the bridge (m)")
    ax.set_ylabel("J⁰ (mm/MN)")
    ax.invert_yaxis()  # deflection is positive downward
    ax.set_title(title)
    ax.legend(fontsize=6, ncol=2)
    return _save(fig, path)


def fig_box_mid_span(entries: Sequence[tuple], path: Path, title="Mid-span MR-IL per batch"):
    """Box plots of the per-run mid-span MR-IL of every batch (Figures 12-13).

    ``entries``: (label, values in m/N) per batch.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(5, 0.6 * len(entries) + 2), 4))
    ax.boxplot([np.asarray(v) * 1e9 for _, v in entries], sym="+")
    ax.set_xticks(
        range(1, len(entries) + 1), [lab for lab, _ in entries], rotation=60, fontsize=7, ha="right"
    )
    ax.set_ylabel("mid-span J⁰ (mm/MN)")
    ax.set_title(title)
    return _save(fig, path)


def fig_properties(
    estimated: dict,
    path: Path,
    true: dict | None = None,
    start: dict | None = None,
    title="Calibrated local properties per run",
) -> Path:
    """Calibrated m_v, I_v and speed per run (Figure 10), with truth and start if known.

    Each dict maps ``m_v``, ``I_v`` (``m_s``, ``I_s`` for a 2-axle vehicle),
    ``speed_mps`` to per-run arrays.
    """
    plt = _plt()
    units = {"m_v": "kg", "I_v": "kg m²", "m_s": "kg", "I_s": "kg m²", "speed_mps": "m/s"}
    keys = [k for k in units if k in estimated]
    fig, axes = plt.subplots(len(keys), 1, figsize=(7, 2.3 * len(keys)), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, k in zip(axes, keys, strict=True):
        n = np.arange(1, len(estimated[k]) + 1)
        if start is not None and k in start:
            ax.plot(n, start[k], "s", mfc="none", color="0.6", ms=4, label="start (mean / GPS)")
        if true is not None and k in true:
            ax.plot(n, true[k], "o", mfc="none", color="k", ms=5, label="true")
        ax.plot(n, estimated[k], "x", color="C3", label="calibrated")
        ax.set_ylabel(f"{k} ({units[k]})")
    axes[0].legend(fontsize=7)
    axes[0].set_title(title)
    axes[-1].set_xlabel("run")
    return _save(fig, path)


def fig_ap_bridge(
    grid,
    ap: dict,
    path: Path,
    true: dict | None = None,
    bridge_length_m=None,
    title="Apparent profile over the bridge",
) -> Path:
    """AP of one run around the bridge under the axles of bogie 1 (Figure 11)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for name, y in ap.items():
        (line,) = ax.plot(grid, np.asarray(y) * 1e3, label=f"{name} calculated")
        if true is not None and name in true:
            ax.plot(
                grid,
                np.asarray(true[name]) * 1e3,
                "--",
                color=line.get_color(),
                label=f"{name} true",
            )
    if bridge_length_m:
        for xb in (0.0, bridge_length_m):
            ax.axvline(xb, color="0.5", lw=0.6)
    ax.set_xlabel("position relative to the bridge start (m)")
    ax.set_ylabel("AP (mm, down +)")
    ax.invert_yaxis()
    ax.set_title(title)
    ax.legend(fontsize=7)
    return _save(fig, path)


def fig_convergence(histories: dict, path: Path, title="Solver convergence") -> Path:
    """Objective against wall time for each solver: ``{name: [(seconds, objective), ...]}``."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, hist in histories.items():
        if hist:
            s, o = np.array(hist, dtype=float).T
            ax.semilogy(s, o, ".-", label=name, ms=3)
    ax.set_xlabel("wall time (s)")
    ax.set_ylabel("objective")
    ax.set_title(title)
    ax.legend(fontsize=7)
    return _save(fig, path)


def fig_refinement(entries: Sequence[tuple], path: Path) -> Path:
    """Within-bogie agreement off the bridge per batch, before and after the refinement.

    ``entries``: (label, R² before, R² after) per batch (the share of the two axles'
    off-bridge AP difference that the track compliance times their dynamic loads explains).
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(5, 0.6 * len(entries) + 2), 3.5))
    i = np.arange(len(entries))
    ax.bar(i - 0.2, [e[1] for e in entries], 0.4, label="calibrated")
    ax.bar(i + 0.2, [e[2] for e in entries], 0.4, label="refined")
    ax.set_xticks(i, [e[0] for e in entries], rotation=60, fontsize=7, ha="right")
    ax.set_ylim(0, 1)
    ax.set_ylabel("R² of c·ΔQ off the bridge")
    ax.set_title("Within-bogie agreement (railopt.refine)")
    ax.legend(fontsize=7)
    return _save(fig, path)


def fixed(v: float, digits: int = 2) -> str:
    """``v`` with ``digits`` decimals, a value that rounds to zero without a sign (a
    healthy baseline's D against itself is ±1e-14, not "-0.00")."""
    text = f"{v:.{digits}f}"
    return text[1:] if text.startswith("-") and float(text) == 0 else text


def interval(ci, digits: int = 2, sep: str = " – ") -> str | None:
    """``lo – hi`` of a 95 % interval for a table, or None where there is none."""
    if not ci or not all(map(math.isfinite, ci)):
        return None
    return f"{fixed(ci[0], digits)}{sep}{fixed(ci[1], digits)}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    """A Markdown table; floats with 2 decimals, None as '–'."""

    def cell(v):
        if v is None:
            return "–"
        if isinstance(v, float):
            return fixed(v)
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def _slug(path: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in Path(path).name or path)


def fig_track(entries: Sequence[tuple], path: Path) -> Path:
    """Off-bridge batch-mean AP in the EN 13848 D1 band (3-25 m), one line per batch.

    ``entries``: ``(name, grid m, mean AP in the band m, its sd mm)``.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for name, x, y, sd in entries:
        ax.plot(x, np.asarray(y) * 1e3, lw=0.8, label=f"{name} (SD {fixed(sd)} mm)")
    ax.set_xlabel("position relative to the bridge start (m)")
    ax.set_ylabel("AP, 3-25 m band (mm, down +)")
    ax.invert_yaxis()
    ax.set_title("Track condition before the bridge (batch mean)")
    ax.legend(fontsize=7)
    return _save(fig, path)


def _drawer(fig_dir: Path, rendered: dict):
    """``draw(name, fn)``: ``fig_dir / name`` from ``rendered`` bytes where it has them,
    else drawn by ``fn(path)``; the path."""

    def draw(name: str, fn) -> Path:
        path = fig_dir / name
        if name in rendered:
            path.write_bytes(rendered[name])
            return path
        with _plt().rc_context(TITLE_RC):
            return fn(path)

    return draw


def analysis_figures(result) -> dict:
    """The figures of :func:`write_assessment` that D does not enter (all but the
    best-estimate route's two), drawn from ``result``'s analyses alone: file name → PNG
    bytes. A worker that analysed a batch draws them there; the command that compares
    it with its baselines writes them (``write_assessment(..., rendered=...)``)."""
    import tempfile
    from dataclasses import replace

    bare = replace(result, batches=tuple(replace(b, damage=None) for b in result.batches))
    with tempfile.TemporaryDirectory() as tmp:
        write_assessment(Path(tmp), bare)
        return {p.name: p.read_bytes() for p in sorted((Path(tmp) / "figures").glob("*.png"))}


def _line_figures(done, draw) -> list:
    """(caption, path) of the MR-IL figures: the paper's J⁰, its bridge part, the best
    estimate and the runs' mid-span values."""
    figs = []
    il_entries = [
        (_slug(b.path), b.analysis.influence.x, b.analysis.influence.j0_mean) for b in done
    ]
    figs.append(
        (
            "Mean fundamental MR-IL per batch (paper's J⁰, Figure 8)",
            draw("mean_mr_il.png", lambda p: fig_mean_il(il_entries, p)),
        )
    )
    bridge = [
        (_slug(b.path), b.analysis.influence.x, b.analysis.influence.lines["bridge"].value)
        for b in done
        if "bridge" in b.analysis.influence.lines
    ]
    if bridge:
        figs.append(
            (
                "Bridge part of J⁰ per batch (track compliance removed)",
                draw(
                    "bridge_mr_il.png",
                    lambda p: fig_mean_il(bridge, p, title="Bridge part of the MR-IL"),
                ),
            )
        )
    best = [
        (_slug(b.path), b.damage.route, b.analysis.influence.lines[b.damage.route])
        for b in done
        if b.damage is not None and b.damage.route in b.analysis.influence.lines
    ]
    if best:
        routes = sorted({r for _, r, _ in best})
        figs.append(
            (
                f"Best-estimate MR-IL per batch (route {', '.join(routes)}: profile and "
                "track compliance removed; what D1 and D2 are read on)",
                draw(
                    "best_mr_il.png",
                    lambda p: fig_mean_il(
                        [(n, ln.x, ln.value) for n, _, ln in best],
                        p,
                        title=f"Best-estimate MR-IL ({', '.join(routes)})",
                    ),
                ),
            )
        )
        runs_mid = [(n, ln.run_mid) for n, _, ln in best if len(ln.run_mid)]
        if runs_mid:
            figs.append(
                (
                    "Mid-span value of every run's own best-estimate line per batch",
                    draw(
                        "box_best_mid_span.png",
                        lambda p: fig_box_mid_span(
                            runs_mid, p, title="Mid-span best-estimate MR-IL per run"
                        ),
                    ),
                )
            )
    figs.append(
        (
            "Mid-span MR-IL of every run per batch (Figures 12-13)",
            draw(
                "box_mid_span.png",
                lambda p: fig_box_mid_span(
                    [(_slug(b.path), b.analysis.influence.mid_span_runs) for b in done], p
                ),
            ),
        )
    )
    return figs


def _track_figures(done, draw) -> list:
    """(caption, path) of the track-condition figure and the first run's AP over the bridge."""
    figs = []
    tracks = [
        (_slug(b.path), t.grid, t.mean_ap_d1, t.sd_d1_mm)
        for b in done
        if (t := b.analysis.track) is not None
    ]
    if tracks:
        figs.append(
            (
                "Track condition: off-bridge batch-mean AP in the 3-25 m band (EN 13848 D1)",
                draw("track_condition.png", lambda p: fig_track(tracks, p)),
            )
        )
    first = done[0].analysis
    prof = first.profiles.runs[0]
    L = first.batch.site.bridge_length_m
    sel = (first.profiles.grid > -L) & (first.profiles.grid < 2 * L)
    ap = {f"axle {h + 1}": prof.ap[h, sel] for h in range(min(2, prof.ap.shape[0]))}
    figs.append(
        (
            f"AP over the bridge, {_slug(first.path)} run 1 (Figure 11)",
            draw(
                "ap_bridge.png",
                lambda p: fig_ap_bridge(first.profiles.grid[sel], ap, p, bridge_length_m=L),
            ),
        )
    )
    return figs


def _property_figures(done, draw, truths) -> list:
    """(caption, path) of each batch's calibrated properties per run (the truth beside them
    where given)."""
    figs = []
    for b in done:
        if b.analysis.calibration is None:
            continue
        props, batch = b.analysis.properties, b.analysis.batch
        keys = (*LOCAL[batch.vehicle.model], "speed_mps")  # m_v, I_v or m_s, I_s
        est = {k: [r.local.get(k) for r in props.runs] for k in keys[:2]}
        est["speed_mps"] = [r.speed_mps for r in props.runs]
        start = {k: [batch.vehicle.local_mean.get(k)] * len(props.runs) for k in keys[:2]}
        start["speed_mps"] = [r.speed_gps_mps for r in batch.runs]
        truth = (truths or {}).get(b.path)
        true = None
        if truth and "runs" in truth:
            true = {k: [r.get(k) for r in truth["runs"]] for k in keys}
            true = {k: v for k, v in true.items() if None not in v}
        name = f"properties_{_slug(b.path)}.png"
        figs.append(
            (
                f"Calibrated properties per run, {_slug(b.path)} (Figure 10)",
                draw(name, partial(fig_properties, est, true=true, start=start)),
            )
        )
    return figs


def _summary_md(result, data) -> list[str]:
    """The report's title, its one-paragraph key and the table of D per batch."""
    rows = []
    for r in data["batches"]:
        ci1, ci2 = r.get("D1_ci95"), r.get("D2_ci95")
        rows.append(
            [
                r["path"],
                r["site_id"],
                r["healthy"],
                r["runs"],
                r.get("D1_percent"),
                interval(ci1),
                r.get("D2_percent"),
                interval(ci2),
                r.get("D1_paper_percent"),
                r.get("D2_paper_percent"),
                r.get("track_sd_d1_mm"),
                r.get("error"),
            ]
        )
    header = [
        "batch",
        "site",
        "healthy",
        "runs",
        "D1 %",
        "D1 95 %",
        "D2 %",
        "D2 95 %",
        "D1 paper %",
        "D2 paper %",
        "track SD 3-25 m (mm)",
        "error",
    ]
    md = [
        f"# Bridge assessment ({result.model} model, {result.method} calibration)",
        "",
        "D1 and D2: loss of flexural rigidity against the site's healthy baseline (Eq 24 "
        "on the influence line with the track profile and the track compliance removed); "
        "the paper's values (Eq 24 on the raw J⁰) beside them.",
        "",
        markdown_table(header, rows),
        "",
    ]
    return md


def _refinement_md(data, draw) -> tuple[list[str], list]:
    """The refinement and track-compliance section and its figure (none without
    refinement records)."""
    md, figs = [], []
    ref_rows = [
        [
            r["path"],
            r["refinement"]["r2_before"],
            r["refinement"]["r2_after"],
            r["refinement"]["applied"],
            *(r["refinement"]["scales"].get(k) for k in ("k_p", "k_s", "m_v", "I_v")),
            r.get("track_compliance_m_per_N", float("nan")) * 1e9,
            r.get("dynamic_loads"),
        ]
        for r in data["batches"]
        if r.get("refinement")
    ]
    if ref_rows:
        md += [
            "## Within-bogie refinement and track compliance",
            "",
            "R²: share of the two axles' off-bridge AP difference that the track compliance "
            "times their dynamic loads explains, with the calibrated and the refined "
            "properties (`railopt.refine`); factors applied; the compliance fitted off the "
            "bridge and whether the cross MR-IL used the dynamic loads.",
            "",
            markdown_table(
                [
                    "batch",
                    "R² calibrated",
                    "R² refined",
                    "applied",
                    "k_p ×",
                    "k_s ×",
                    "m_v ×",
                    "I_v ×",
                    "compliance (mm/MN)",
                    "dynamic loads",
                ],
                ref_rows,
            ),
            "",
        ]
        figs.append(
            (
                "Within-bogie agreement before and after the refinement",
                draw(
                    "refinement.png",
                    lambda p: fig_refinement(
                        [(_slug(r[0]), r[1] or np.nan, r[2] or np.nan) for r in ref_rows], p
                    ),
                ),
            )
        )
    return md, figs


def write_assessment(
    out: Path, result, truths: dict | None = None, rendered: dict | None = None
) -> Path:
    """``out/assessment.json``, the figures and ``out/report.md`` of an assessment.

    ``truths`` optionally maps a batch path to its ``truth.json`` (synthetic batches), to
    draw the true properties beside the calibrated ones; the analysis never reads it.
    ``rendered`` maps figure file names to PNG bytes drawn already (elsewhere, from the
    same data: :func:`analysis_figures`), which are written instead of drawn again.
    """
    from .assess import assessment_json
    from .batch import write_json

    out = Path(out)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    draw = _drawer(fig_dir, rendered or {})
    data = assessment_json(result)
    write_json(out / "assessment.json", data)
    done = [b for b in result.batches if b.analysis is not None]
    figs = []
    if done:
        figs += _line_figures(done, draw)
        figs += _track_figures(done, draw)
        figs += _property_figures(done, draw, truths)
    md = _summary_md(result, data)
    ref_md, ref_figs = _refinement_md(data, draw)
    md += ref_md
    figs += ref_figs
    for caption, path in figs:
        md += [f"## {caption}", "", f"![{caption}](figures/{Path(path).name})", ""]
    (out / "report.md").write_text("\n".join(md), encoding="utf-8")
    return out / "assessment.json"
