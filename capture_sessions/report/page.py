"""``write_report``: one self-contained HTML page for recorded sessions (no network).

Per session: the recorded anchor row against the one the pixels give (the ``qa`` table,
measured first when a session has none), the anchor error histogram, the error against
displacement (a plot and a table) and against confidence (a table), per-row displacement
curves of sample pairs with their anchor rows marked, the motion histogram, drops and
pauses over time (the manifest's ``drops`` and ``events``), the RS trigger jitter (from the
recorded RS trigger times), and sample pairs with their anchor rows drawn. Plots are inline
SVG (``capture_sessions.report.svg``); images are inline PNG data URIs. Every file the
report reads is checked against the manifest first (``read_pair_images``); a pair that
fails is left out and listed with the reason.
"""

from __future__ import annotations

import base64
import os
import warnings
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from html import escape
from itertools import pairwise
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from capture_sessions.durable import TMP_SUFFIX, unlink_quietly, write_atomic
from capture_sessions.format import NOT_NEEDED_REASON
from capture_sessions.paths import SessionFileError
from capture_sessions.qa.accuracy import (
    TABLE_HEADER,
    AccuracyRow,
    PairError,
    by_confidence,
    by_motion,
    compared,
    pair_error,
)
from capture_sessions.qa.anchor import analyse_pair
from capture_sessions.qa.images import as_rgb8, png_rgb, read_pair_images
from capture_sessions.qa.results import read_qa
from capture_sessions.qa.session import (
    ANCHOR_TOLERANCE,
    MIN_CONFIDENCE,
    flagged_pairs,
    run_qa,
    summarise,
)
from capture_sessions.report.svg import COLOURS, Plot, histogram, padded_range
from capture_sessions.store import SessionReader, open_session

REPORT_FILE = "index.html"
SAMPLE_PAIRS = 4  # pairs shown with their displacement curves and images
SAMPLE_IMAGE_WIDTH_PX = 320
SKIPPED_LISTED = 20  # skipped pairs listed by reason, per session (the rest counted)
FLAGGED_SHOWN = 8  # flagged pairs shown with their images, per session (all are listed)
JITTER_MIN_SPAN_US = 2.0  # the jitter histogram spans this much at least
RECORDED, ESTIMATED = COLOURS[2], COLOURS[1]
PAGE_STYLE = (
    "body{font-family:sans-serif;margin:16px;color:#222}"
    "figure{display:inline-block;margin:6px;vertical-align:top}"
    "figcaption{font-size:12px;max-width:460px}"
    "table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;padding:2px 6px}"
    ".pair{position:relative;display:inline-block}.pair svg{position:absolute;left:0;top:0}"
    ".tables table{display:inline-table;margin:6px;vertical-align:top}"
)


@dataclass(frozen=True)
class Sample:
    """A sample pair: its record and images."""

    record: dict[str, Any]
    rs: np.ndarray
    gs: np.ndarray


@dataclass(frozen=True)
class SessionData:
    """What the report shows of one session, read from its files."""

    reader: SessionReader
    records: list[dict[str, Any]]
    qa: dict[int, dict[str, Any]]
    drops: list[dict[str, Any]]
    events: list[dict[str, Any]]
    samples: list[Sample]
    skipped: dict[int, str]  # pair index: why its files were not used
    flagged: list[Sample]  # the first FLAGGED_SHOWN pairs QA flagged, anchor mismatches first


def load_session(ref: str | os.PathLike[str], data_root: str | os.PathLike[str] | None,
                 workers: int) -> SessionData:  # fmt: skip
    """Read a session's records, drops, events, QA rows (running QA if it never ran) and
    sample pairs; pairs whose files fail their checks are skipped, with the reason."""
    reader = open_session(ref, data_root)
    qa = read_qa(reader.session_dir)
    skipped: dict[int, str] = {}
    if not qa and reader.pair_count():
        (measured,) = run_qa([reader.session_dir], workers)
        skipped.update(measured.skipped)
        qa = read_qa(reader.session_dir)
    records = list(reader.pairs())
    files = reader.files()

    def loaded(chosen: list[dict[str, Any]]) -> list[Sample]:
        out = []
        for record in chosen:
            index = record["pair_index"]
            size_px = (record["width"], record["height"])
            try:
                rs, gs = read_pair_images(
                    reader.session_dir, files[index]["rs"], files[index]["gs"], size_px
                )
            except SessionFileError as error:
                skipped[index] = str(error)
                continue
            out.append(Sample(record, rs, gs))
        return out

    samples = loaded(sample_records(records, qa))
    flagged = loaded(flagged_records(records, qa)[:FLAGGED_SHOWN])
    return SessionData(
        reader, records, qa, reader.drops(), reader.events(), samples, skipped, flagged
    )


def flagged_records(
    records: list[dict[str, Any]], qa: dict[int, dict[str, Any]]
) -> list[dict[str, Any]]:
    """The records of the pairs QA flagged, anchor mismatches first, then in pair order."""
    flagged = [r for r in records if qa.get(r["pair_index"], {}).get("flags")]
    return sorted(flagged, key=lambda r: "anchor_mismatch" not in qa[r["pair_index"]]["flags"])


def _figure(svg: str, caption: str, figure_id: str) -> str:
    """A plot with its caption."""
    return (
        f'<figure class="plot" id="{figure_id}">{svg}'
        f"<figcaption>{escape(caption)}</figcaption></figure>"
    )


def anchor_plot(data: SessionData) -> Plot:
    """Recorded anchor row (x) against the row the pixels give (y), with the diagonal."""
    height = data.records[0]["height"]
    plot = Plot("Anchor row: recorded vs pixels", "recorded anchor row", "estimated anchor row",
                (0, height - 1), (0, height - 1))  # fmt: skip
    plot.line([0, height - 1], [0, height - 1], "#999", "equal", dashed=True)
    xs, ys = [], []
    for record in data.records:
        row = data.qa.get(record["pair_index"], {}).get("anchor_row_pixels")
        if row is not None:
            xs.append(record["anchor_row_output"])
            ys.append(row)
    plot.points(xs, ys, ESTIMATED, "pairs")
    return plot


def error_histogram(data: SessionData) -> Plot:
    """Histogram of estimated minus recorded anchor row."""
    errors = [
        r["anchor_error_rows"] for r in data.qa.values() if r["anchor_error_rows"] is not None
    ]
    edges, counts = histogram(errors or [0.0])
    plot = Plot("Anchor error", "estimated - recorded (rows)", "pairs",
                (edges[0], edges[-1]), (0, max(1, int(counts.max())) * 1.1))  # fmt: skip
    plot.bars(edges, counts if errors else np.zeros_like(counts), COLOURS[0])
    plot.vline(0.0, "#555")
    return plot


def pair_errors(data: SessionData) -> list[PairError]:
    """Each measured pair's anchor error, displacement and confidence (``qa`` table)."""
    out = []
    for record in data.records:
        row = data.qa.get(record["pair_index"])
        if row is not None:
            out.append(
                pair_error(
                    row["anchor_row_pixels"],
                    record["anchor_row_output"],
                    record["height"],
                    record["width"],
                    row["motion_px"],
                    row["anchor_confidence"],
                )  # fmt: skip
            )
    return out


def error_motion_plot(data: SessionData) -> Plot:
    """|estimated - recorded anchor| (% of the height) of each estimate against the pair's
    displacement (95th percentile, % of the width); the pairs the QA compares (confident
    enough) apart from the others, the tolerance drawn."""
    errors = pair_errors(data)
    chosen = compared(errors)
    others = [e for e in errors if e.error_share is not None and e.confidence < MIN_CONFIDENCE]
    xs = [100 * e.motion_share for e in errors]
    tolerance = 100 * ANCHOR_TOLERANCE
    top = max([2 * tolerance, *(100 * abs(e.error_share or 0.0) for e in errors)])
    x_range = padded_range([0.0, *xs])
    plot = Plot("Anchor error vs motion", "RS-to-GS displacement, 95th pct (% of width)",
                "|estimated - recorded| (% of height)", x_range, (0.0, 1.05 * top))  # fmt: skip
    plot.line(list(x_range), [tolerance] * 2, "#999", f"{tolerance:g} %", dashed=True)
    for shown, colour, label in ((chosen, ESTIMATED, "compared"),
                                 (others, COLOURS[5], "not compared")):  # fmt: skip
        plot.points([100 * e.motion_share for e in shown],
                    [100 * abs(e.error_share or 0.0) for e in shown], colour, label)  # fmt: skip
    return plot


def _accuracy_table(title: str, rows: list[AccuracyRow], table_id: str) -> str:
    """One of the error tables (``capture_sessions.qa.accuracy``)."""
    head = "".join(f"<th>{escape(h)}</th>" for h in [title, *TABLE_HEADER[1:]])
    body = "".join(
        "<tr>" + "".join(f"<td>{escape(c)}</td>" for c in row.cells()) + "</tr>" for row in rows
    )
    return f'<table class="accuracy" id="{table_id}"><tr>{head}</tr>{body}</table>'


def accuracy_tables(data: SessionData) -> str:
    """The anchor error by displacement and by confidence, side by side."""
    errors = pair_errors(data)
    return (
        '<div class="tables">'
        + _accuracy_table("displacement (of width)", by_motion(errors), "table-error-motion")
        + _accuracy_table("confidence", by_confidence(errors), "table-error-confidence")
        + "</div>"
    )


def motion_histogram(data: SessionData) -> Plot:
    """Histogram of each pair's motion (95th percentile displacement, share of the width)."""
    width = data.records[0]["width"]
    motion = [100 * r["motion_px"] / width for r in data.qa.values()]
    edges, counts = histogram(motion or [0.0])
    plot = Plot("Motion", "RS-to-GS displacement, 95th pct (% of width)", "pairs",
                (edges[0], edges[-1]), (0, max(1, int(counts.max())) * 1.1))  # fmt: skip
    plot.bars(edges, counts, COLOURS[4])
    return plot


def _seconds(host_time_ns: int, start_ns: int) -> float:
    return (host_time_ns - start_ns) / 1e9


def timeline_plot(data: SessionData) -> Plot:
    """Pairs, drops and pauses over the session's time (host clock)."""
    times = [r["host_time_ns"] for r in data.records]
    times += [d["host_time_ns"] for d in data.drops] + [e["host_time_ns"] for e in data.events]
    start_ns = min(times)
    end_s = max(_seconds(t, start_ns) for t in times)
    plot = Plot("Drops and pauses over time", "time since start (s)", "",
                (0, max(end_s, 1e-3)), (0, 3))  # fmt: skip
    pause_start: float | None = None
    for event in data.events:
        t = _seconds(event["host_time_ns"], start_ns)
        if event["kind"] == "pause":
            pause_start = t
        elif event["kind"] == "resume" and pause_start is not None:
            plot.span(pause_start, t, COLOURS[1], "paused")
            pause_start = None
    if pause_start is not None:
        plot.span(pause_start, end_s, COLOURS[1], "paused")
    plot.ticks_at([_seconds(t, start_ns) for t in times[: len(data.records)]], 1.7, 2.7,
                  COLOURS[0], f"pairs ({len(data.records)})")  # fmt: skip
    drops = [_seconds(d["host_time_ns"], start_ns) for d in data.drops]
    plot.ticks_at(drops, 0.3, 1.3, COLOURS[3], f"drops ({len(drops)})")
    return plot


def trigger_periods_us(records: Sequence[dict[str, Any]]) -> np.ndarray:
    """RS trigger periods (us per trigger index) between consecutive recorded pairs."""
    ordered = sorted(
        (r["rs_trigger_index"], r["rs_trigger_time_us"])
        for r in records
        if r["rs_trigger_index"] is not None
    )
    periods = [(t1 - t0) / (i1 - i0) for (i0, t0), (i1, t1) in pairwise(ordered) if i1 > i0]
    return np.asarray(periods, float)


def jitter_plot(data: SessionData) -> tuple[Plot, float | None]:
    """Histogram of the RS trigger period's deviation from its median, and its std (us)."""
    periods = trigger_periods_us(data.records)
    deviation = periods - np.median(periods) if periods.size else periods
    edges, counts = histogram(deviation.tolist() or [0.0], min_span=JITTER_MIN_SPAN_US)
    plot = Plot("RS trigger jitter", "period - median period (us)", "periods",
                (edges[0], edges[-1]), (0, max(1, int(counts.max())) * 1.1))  # fmt: skip
    plot.bars(edges, counts, COLOURS[5])
    return plot, float(np.std(deviation)) if deviation.size >= 2 else None


IMU_PLOT_POINTS = 2000  # gyroscope samples drawn at most (evenly decimated)


def imu_plots(data: SessionData) -> tuple[Plot, Plot] | None:
    """The gyroscope's three axes over the session, and a histogram of the angular rate
    (deg/s); None when the session recorded no IMU."""
    gyro = data.reader.imu("gyro")
    placed = np.isfinite(gyro.mcu_time_us)
    if placed.sum() < 2:
        return None
    times_s = (gyro.mcu_time_us[placed] - gyro.mcu_time_us[placed][0]) / 1e6
    rates = np.rad2deg(gyro.values[placed])
    step = max(1, len(times_s) // IMU_PLOT_POINTS)
    span_s = (0.0, max(float(times_s[-1]), 1e-3))
    over_time = Plot("Gyroscope (IMU axes)", "time (s, MCU clock)", "deg/s", span_s,
                     padded_range(rates.ravel().tolist()))  # fmt: skip
    for axis, colour in zip(range(3), (COLOURS[0], COLOURS[4], COLOURS[3]), strict=True):
        over_time.line(times_s[::step].tolist(), rates[::step, axis].tolist(), colour, "xyz"[axis])
    speed = np.linalg.norm(rates, axis=1)
    edges, counts = histogram(speed.tolist())
    spread = Plot("Angular rate", "|angular velocity| (deg/s)", "samples",
                  (edges[0], edges[-1]), (0, max(1, int(counts.max())) * 1.1))  # fmt: skip
    spread.bars(edges, counts, COLOURS[2])
    return over_time, spread


def sample_records(
    records: list[dict[str, Any]], qa: dict[int, dict[str, Any]], count: int = SAMPLE_PAIRS
) -> list[dict[str, Any]]:
    """Pairs spread over the session, preferring ones the pixels gave an anchor for."""
    estimated = [
        r for r in records if qa.get(r["pair_index"], {}).get("anchor_row_pixels") is not None
    ]
    pool = estimated if len(estimated) >= count else records
    picks = np.linspace(0, len(pool) - 1, min(count, len(pool))).round().astype(int)
    return [pool[i] for i in sorted(set(picks.tolist()))]


def row_displacement_px(rs: np.ndarray, gs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows (pair px) and each row's median x and y displacement (pair px, NaN where a row
    has no texture), measured on the estimator's reduced copy."""
    analysis = analyse_pair(rs, gs)
    grid_flow = analysis.grid_flow_px
    height = rs.shape[0]
    if grid_flow is None:
        return np.arange(height, dtype=float), np.full((height, 2), np.nan)
    masked = np.where(analysis.textured[..., None], grid_flow, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # rows without texture: NaN
        per_row = np.nanmedian(masked, axis=1) / analysis.scale  # (h / 2, 2)
    rows = (2 * np.arange(per_row.shape[0]) + 1) / analysis.scale - 0.5  # grid row centres
    return rows, per_row


def displacement_plot(data: SessionData, sample: Sample) -> Plot:
    """Per-row displacement of one pair, with its recorded and estimated anchor rows."""
    record = sample.record
    rows, per_row = row_displacement_px(sample.rs, sample.gs)
    values = per_row.ravel().tolist()
    plot = Plot(f"Pair {record['pair_index']}: displacement per row", "row", "RS to GS (px)",
                (0, record["height"] - 1), padded_range(values))  # fmt: skip
    plot.line(rows.tolist(), per_row[:, 0].tolist(), COLOURS[0], "x")
    plot.line(rows.tolist(), per_row[:, 1].tolist(), COLOURS[4], "y")
    plot.vline(record["anchor_row_output"], RECORDED, "recorded anchor")
    estimated = data.qa.get(record["pair_index"], {}).get("anchor_row_pixels")
    if estimated is not None:
        plot.vline(estimated, ESTIMATED, "estimated anchor")
    return plot


def _png_data_uri(rgb: np.ndarray) -> str:
    """An RGB image as a PNG data URI."""
    return "data:image/png;base64," + base64.b64encode(png_rgb(rgb)).decode("ascii")


def pair_images(data: SessionData, sample: Sample) -> str:
    """RS and GS side by side, scaled down, with the anchor rows drawn across both."""
    record = sample.record
    height, width = record["height"], record["width"]
    scale = min(1.0, SAMPLE_IMAGE_WIDTH_PX / width)
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    estimated = data.qa.get(record["pair_index"], {}).get("anchor_row_pixels")
    out = []
    for role, image in (("rs", sample.rs), ("gs", sample.gs)):
        rgb, _ = as_rgb8(image)
        small = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        lines = [(record["anchor_row_output"], RECORDED)]
        if estimated is not None:
            lines.append((estimated, ESTIMATED))
        marks = "".join(
            f'<line x1="0" x2="{size[0]}" y1="{(row + 0.5) * scale:.1f}" '
            f'y2="{(row + 0.5) * scale:.1f}" stroke="{colour}" stroke-width="2"/>'
            for row, colour in lines
        )
        out.append(
            f'<span class="pair"><img src="{_png_data_uri(small)}" width="{size[0]}" '
            f'height="{size[1]}" alt="{role.upper()} of pair {record["pair_index"]}">'
            f'<svg xmlns="http://www.w3.org/2000/svg" width="{size[0]}" height="{size[1]}">'
            f"{marks}</svg></span>"
        )
    caption = (
        f"Pair {record['pair_index']}: RS (left), GS (right); recorded anchor row "
        f"{record['anchor_row_output']:.1f} (green)"
        + (f", from the pixels {estimated:.1f} (orange)" if estimated is not None else "")
    )
    return (
        f'<figure class="sample" id="sample-{record["pair_index"]}">{"".join(out)}'
        f"<figcaption>{escape(caption)}</figcaption></figure>"
    )


def _summary_table(data: SessionData) -> str:
    """Key numbers of the session."""
    summary = summarise(list(data.qa.values()), data.records[0]["height"] if data.records else None)
    flags = ", ".join(f"{k} {v}" for k, v in summary["flags"].items() if v) or "none"
    median = summary["anchor_error_rows_median"]
    rows = [
        ("session", data.reader.session_id),
        ("status", data.reader.status()),
        ("pairs", len(data.records)),
        ("drops", len(data.drops)),
        ("pauses", sum(e["kind"] == "pause" for e in data.events)),
        ("anchor estimated / compared / mismatches",
         f"{summary['anchor_estimated']} / {summary['anchor_compared']} / "
         f"{summary['anchor_mismatches']}"),
        ("median |anchor error|", "-" if median is None else f"{median:.2f} rows"),
        ("QA flags", flags),
        ("pairs without QA results", len(data.records) - len(data.qa)),
        ("pairs skipped (a file failed its checks)", len(data.skipped)),
    ]  # fmt: skip
    body = "".join(f"<tr><th>{escape(k)}</th><td>{escape(str(v))}</td></tr>" for k, v in rows)
    return f'<table class="summary">{body}</table>'


def session_section(data: SessionData) -> str:
    """The report's section of one session."""
    sid = escape(data.reader.session_id)
    if not data.records:
        return (
            f"<section><h2>{sid}</h2>{_summary_table(data)}{_skipped_list(data)}"
            "<p>No pairs.</p></section>"
        )
    jitter, jitter_std = jitter_plot(data)
    jitter_text = "-" if jitter_std is None else f"{jitter_std:.2f} us"
    figures = [
        _figure(anchor_plot(data).svg(), "Each pair's recorded anchor row against the row its "
                "pixels give (qa table); on the dashed line they agree.", "plot-anchor"),
        _figure(error_histogram(data).svg(), "Estimated minus recorded anchor row.", "plot-error"),
        _figure(error_motion_plot(data).svg(), "Each estimate's error against the pair's "
                f"motion; the QA compares those of confidence {MIN_CONFIDENCE:g} or more.",
                "plot-error-motion"),
        _figure(motion_histogram(data).svg(), "How much the content moves between RS and GS.",
                "plot-motion"),
        _figure(timeline_plot(data).svg(), "Recorded pairs (blue), dropped triggers (red) and "
                "pauses (shaded) on the host clock.", "plot-timeline"),
        _figure(jitter.svg(), f"RS trigger period around its median; std {jitter_text}.",
                "plot-jitter"),
    ]  # fmt: skip
    imu = imu_plots(data)
    if imu is not None:
        figures += [
            _figure(imu[0].svg(), "The board's gyroscope over the session (IMU axes, MCU "
                    "clock).", "plot-imu"),
            _figure(imu[1].svg(), "How fast the rig turned: the angular rate of every "
                    "gyroscope sample.", "plot-imu-rates"),
        ]  # fmt: skip
    for sample in data.samples:
        figures.append(
            _figure(
                displacement_plot(data, sample).svg(),
                "Median RS-to-GS displacement of "
                "each row's textured pixels: zero at the anchor row.",
                f"plot-rows-{sample.record['pair_index']}",
            )  # fmt: skip
        )
    images = "".join(pair_images(data, sample) for sample in data.samples)
    return (
        f"<section><h2>{sid}</h2>{_summary_table(data)}{_skipped_list(data)}"
        f"<div>{''.join(figures)}</div>"
        f"<h3>Anchor error against motion and confidence</h3>{accuracy_tables(data)}"
        f"<h3>Sample pairs</h3><div>{images}</div>"
        f"{_flagged_section(data)}{_drops_table(data)}</section>"
    )


def _skipped_list(data: SessionData) -> str:
    """The pairs left out of the report, each with its reason (the first ``SKIPPED_LISTED``)."""
    if not data.skipped:
        return ""
    items = [f"<li>{escape(reason)}</li>" for reason in data.skipped.values()]
    if len(items) > SKIPPED_LISTED:
        items = items[:SKIPPED_LISTED] + [f"<li>and {len(items) - SKIPPED_LISTED} more</li>"]
    return (
        "<p>Pairs left out: a file failed its checks against the manifest (restore it from "
        f'the session\'s original copy):</p><ul class="skipped">{"".join(items)}</ul>'
    )


def _flagged_section(data: SessionData) -> str:
    """Every pair QA flagged (index, flags, recorded and estimated anchor row, confidence),
    and the first ``FLAGGED_SHOWN`` with their images."""
    rows = flagged_pairs([data.qa[r["pair_index"]] for r in flagged_records(data.records, data.qa)])
    if not rows:
        return "<h3>Flagged pairs</h3><p>QA flagged no pair.</p>"

    def row_cells(row: dict[str, Any]) -> str:
        def rows_text(value: float | None) -> str:
            return "-" if value is None else f"{value:.1f}"

        cells = [
            str(row["pair_index"]), ", ".join(row["flags"]),
            rows_text(row["anchor_row_recorded"]), rows_text(row["anchor_row_pixels"]),
            rows_text(row["anchor_error_rows"]), f"{row['anchor_confidence']:.2f}",
        ]  # fmt: skip
        return "<tr>" + "".join(f"<td>{escape(c)}</td>" for c in cells) + "</tr>"

    header = "".join(
        f"<th>{h}</th>" for h in ("pair", "flags", "recorded anchor row",
                                  "from the pixels", "error (rows)", "confidence")
    )  # fmt: skip
    table = f'<table class="flagged"><tr>{header}</tr>{"".join(map(row_cells, rows))}</table>'
    images = "".join(pair_images(data, sample) for sample in data.flagged)
    shown = f"<p>The first {len(data.flagged)}, with their images:</p>" if data.flagged else ""
    return f"<h3>Flagged pairs ({len(rows)})</h3>{table}{shown}<div>{images}</div>"


def _drops_table(data: SessionData) -> str:
    """The dropped triggers by reason (slots after the --pairs target counted apart)."""
    reasons = Counter(d["reason"] for d in data.drops)
    not_needed = reasons.pop(NOT_NEEDED_REASON, 0)
    note = f"<p>Slots not needed after the pair target: {not_needed}.</p>" if not_needed else ""
    if not reasons:
        return f"<h3>Drops</h3><p>No trigger was dropped.</p>{note}"
    body = "".join(
        f"<tr><td>{escape(reason)}</td><td>{n}</td></tr>" for reason, n in reasons.most_common()
    )
    return (
        f'<h3>Drops by reason</h3><table class="drops"><tr><th>reason</th><th>triggers</th>'
        f"</tr>{body}</table>{note}"
    )


def render_report(sessions: Iterable[SessionData]) -> str:
    """The whole HTML page."""
    sections = [session_section(data) for data in sessions]
    return (
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
        "<title>Session report</title>"
        f"<style>{PAGE_STYLE}</style></head><body><h1>Session report</h1>"
        f"{''.join(sections)}</body></html>"
    )


@dataclass(frozen=True)
class WrittenReport:
    """A report written: its page, and the pairs it left out (``session: reason``)."""

    path: Path
    skipped: list[str]


def write_report(
    session_refs: Iterable[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    data_root: str | os.PathLike[str] | None = None,
    workers: int = 1,
) -> WrittenReport:
    """Write ``index.html`` of the sessions into ``out_dir`` (created; an old page, or a
    link in its place, is replaced, never written through)."""
    sessions = [load_session(ref, data_root, workers) for ref in session_refs]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / REPORT_FILE
    unlink_quietly(path.with_name(path.name + TMP_SUFFIX))
    write_atomic(path, [render_report(sessions).encode()])
    skipped = [
        f"{d.reader.session_id}: {reason}" for d in sessions for reason in d.skipped.values()
    ]
    return WrittenReport(path, skipped)
