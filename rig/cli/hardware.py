"""``rig hardware check``: the first-day checks of a new board and cameras, with a report.

The checks are :mod:`rig.daemon.hardware_check`'s: through the running daemon by default
(the MCU and the cameras), or straight on the MCU's port with ``--port`` (the MCU alone).
The disk write rate is measured here, on the daemon's host, under its sessions root.
"""

from __future__ import annotations

import datetime
import html
import json
import sys
import time
from pathlib import Path
from typing import Any

import click

from rig.cli.options import FullHelpGroup, json_option, socket_option
from rig.daemon import commands as cmd

MARKS = {"pass": "PASS", "fail": "FAIL", "skip": "SKIP"}
REPLY_SLACK_S = 180.0  # beyond the window: the clock model, the backlog, the pings
RESULT_FILE = "result.json"
REPORT_FILE = "report.html"
PAGE_STYLE = (
    "body{font-family:sans-serif;margin:16px;color:#222;max-width:1200px}"
    "table{border-collapse:collapse;font-size:13px;margin-bottom:12px}"
    "td,th{border:1px solid #ccc;padding:3px 6px;vertical-align:top;text-align:left}"
    "pre{background:#f6f6f6;padding:6px;font-size:12px;overflow-x:auto}"
    ".pass{background:#dff0d8}.fail{background:#f2dede}.skip{background:#eee}"
    ".verdict{font-size:18px;font-weight:bold}"
)


@click.group(cls=FullHelpGroup)
def hardware() -> None:
    """First-day checks of a new rig's MCU, cameras, USB link and disk."""


@hardware.command("check")
@socket_option()
@click.option(
    "--port",
    default=None,
    help="Check the sync MCU alone on this serial port (no daemon, no cameras): only the "
    "MCU checks run.",
)
@click.option(
    "--duration-s", type=click.FloatRange(cmd.MIN_CHECK_DURATION_S), default=30.0,
    show_default=True,
    help="The measuring window: RS FSIN lock and jitter, GS latency, the strobes or loopback.",
)  # fmt: skip
@click.option(
    "--loopback", is_flag=True,
    help="Run the loopback self-test instead of the strobe check: the trigger outputs are "
    "wired back to the strobe inputs (not the camera strobes).",
)  # fmt: skip
@click.option(
    "--rs-input", type=click.IntRange(0), default=0, show_default=True,
    help="With --loopback: the strobe input the RS trigger output is wired back to.",
)  # fmt: skip
@click.option(
    "--gs-input", type=click.IntRange(0), default=1, show_default=True,
    help="With --loopback: the strobe input the GS trigger output is wired back to.",
)  # fmt: skip
@click.option(
    "--pings", type=click.IntRange(cmd.MIN_PINGS), default=200, show_default=True,
    help="Pings of the USB round-trip check.",
)  # fmt: skip
@click.option(
    "--disk-mb", type=click.IntRange(0), default=256, show_default=True,
    help="MB written (fsync'ed) under the sessions root to measure the disk; 0 skips it.",
)  # fmt: skip
@click.option(
    "--report", "report_dir", type=click.Path(file_okay=False), default=None,
    help="Also write DIR/result.json and DIR/report.html (self-contained, for a bug report).",
)  # fmt: skip
@json_option()
def check(
    socket_path: str | None,
    port: str | None,
    duration_s: float,
    loopback: bool,
    rs_input: int,
    gs_input: int,
    pings: int,
    disk_mb: int,
    report_dir: str | None,
    as_json: bool,
) -> None:
    """Measure the new rig and say, per check, PASS/FAIL/SKIP, the figures and the fix.

    Checks: the MCU (firmware, protocol, board), the camera strobes (or with --loopback the
    loopback self-test), RS FSIN lock and frame-interval jitter, GS snapshot latency, the
    IMU (not supported yet: skipped), the USB round trip and the disk write rate against
    the configured capture. Runs through the daemon (no session may be recording), or on
    the MCU alone with --port. Exits 0 when no check failed, 1 when one did, 2 on usage
    errors.
    """
    from rig.daemon.hardware_check import Options

    if port is not None and socket_path is not None:
        raise click.UsageError("--port checks the MCU without a daemon: give --port or --socket")
    try:  # the daemon's rules, for --port too
        cmd.HardwareCheck(duration_s, loopback, rs_input, gs_input, pings)
    except ValueError as error:
        raise click.UsageError(str(error)) from None
    options = Options(duration_s, loopback, rs_input, gs_input, pings)
    started = _utc_now()
    reply = _run_port(port, options) if port is not None else _run_daemon(socket_path, options)
    checks = reply["checks"]
    checks.append(_disk_check(reply, disk_mb, port is not None))
    report = _report(reply, options, port, socket_path, started)
    if report_dir is not None:
        try:
            written = write_report(Path(report_dir), report)
        except OSError as error:
            message = f"cannot write the report to {report_dir}: {error}"
            raise click.ClickException(message) from None
    if as_json:
        click.echo(json.dumps(report))
    else:
        click.echo(render_text(report))
        if report_dir is not None:
            click.echo(f"report: {', '.join(str(p) for p in written)}")
    if not report["ok"]:
        sys.exit(1)


def _utc_now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def _run_port(port: str, options) -> dict[str, Any]:
    from rig.daemon.hardware_check import run_mcu_only

    try:
        return _with_progress(lambda: run_mcu_only(port, options), options, port_mode=True)
    except ValueError as error:
        raise click.UsageError(str(error)) from None


def _run_daemon(socket_path: str | None, options) -> dict[str, Any]:
    from rig.cli.options import call_daemon

    return _with_progress(
        lambda: call_daemon(
            socket_path,
            "hardware_check",
            timeout_s=options.duration_s + REPLY_SLACK_S,
            duration_s=options.duration_s,
            loopback=options.loopback,
            rs_input=options.rs_input,
            gs_input=options.gs_input,
            pings=options.pings,
        ),
        options,
        port_mode=False,
    )


def _with_progress(work, options, *, port_mode: bool) -> dict[str, Any]:
    """Run ``work`` in a thread, showing the window's elapsed seconds on stderr (a terminal)."""
    from tqdm import tqdm

    from rig.cli.progress import Background

    background = Background(work, "hardware-check")
    window_s = options.duration_s if options.loopback or not port_mode else 0.0
    what = "window" if window_s else "pings"
    total = max(window_s, options.pings * 0.011)
    started = time.monotonic()
    with tqdm(
        total=round(total, 1), unit="s", desc=f"hardware check ({what})", disable=None,
        file=sys.stderr, leave=False, bar_format="{desc}: {bar} {n:.0f}/{total:.0f} s",
    ) as bar:  # fmt: skip
        while background.wait(0.25):
            bar.n = min(round(time.monotonic() - started, 1), bar.total)
            bar.refresh()
    return background.result()


def _disk_check(reply: dict[str, Any], disk_mb: int, port_mode: bool) -> dict[str, Any]:
    from rig.daemon.hardware_check import disk_write_check, measure_disk_write, skipped

    if port_mode:
        return skipped("disk_write_rate", "--port checks the MCU alone (no rig config)").as_dict()
    if disk_mb == 0:
        return skipped("disk_write_rate", "not measured (--disk-mb 0)").as_dict()
    from tqdm import tqdm

    root = Path(reply["data_root"])
    with tqdm(
        total=disk_mb * 1_000_000, unit="B", unit_scale=True, desc="disk write", disable=None,
        file=sys.stderr, leave=False,
    ) as bar:  # fmt: skip
        try:
            measured = measure_disk_write(root, disk_mb, bar.update)
        except OSError as error:
            return {
                "name": "disk_write_rate",
                "status": "fail",
                "ok": False,
                "summary": f"cannot write under {root}",
                "measured": {"path": str(root), "error": str(error)},
                "fix": f"{error}: make rig.data_root a writable directory on the sessions' disk",
                "host": False,
            }
    return disk_write_check(measured, reply["capture_write"]).as_dict()


def _report(
    reply: dict[str, Any],
    options,
    port: str | None,
    socket_path: str | None,
    started: str,
) -> dict[str, Any]:
    """The whole report: verdict, counts, where it ran, versions, config, every check."""
    from rig.cli.options import socket_path_or_default

    checks = reply["checks"]
    counts = {status: sum(c["status"] == status for c in checks) for status in MARKS}
    return {
        "ok": counts["fail"] == 0,
        "counts": counts,
        "mode": "port" if port is not None else "daemon",
        "target": port if port is not None else str(socket_path_or_default(socket_path)),
        "strobe_inputs": _strobe_inputs(options, port is not None),
        "started_utc": started,
        "finished_utc": _utc_now(),
        "options": {
            "duration_s": options.duration_s,
            "loopback": options.loopback,
            "rs_input": options.rs_input,
            "gs_input": options.gs_input,
            "pings": options.pings,
        },
        "software": reply.get("software", {}),
        "backend": reply.get("backend", ""),
        "calibration_id": reply.get("calibration_id", ""),
        "mcu": reply.get("mcu", {}),
        "window": reply.get("window", {}),
        "capture_write": reply.get("capture_write"),
        "data_root": reply.get("data_root", ""),
        "config": reply.get("config"),
        "checks": checks,
    }


def _strobe_inputs(options, port_mode: bool) -> str:
    if options.loopback:
        return (
            f"loopback self-test (loopback_selftest): RS line -> strobe input "
            f"{options.rs_input}, GS line -> strobe input {options.gs_input}"
        )
    if port_mode:
        return "not checked: the camera strobes need the cameras, the loopback --loopback"
    return "camera strobes (strobes_wired); with loopback wires on, run --loopback instead"


# -- output -----------------------------------------------------------------------------------


def mark(check: dict[str, Any]) -> str:
    """PASS, FAIL or SKIP; a failure the host caused is marked [HOST]."""
    text = MARKS[check["status"]]
    return f"{text} [HOST]" if check["status"] == "fail" and check.get("host") else text


def verdict(report: dict[str, Any]) -> str:
    """The last line: the counts and the failed checks."""
    counts = report["counts"]
    failed = [c["name"] for c in report["checks"] if c["status"] == "fail"]
    line = f"{counts['pass']} passed, {counts['fail']} failed, {counts['skip']} skipped"
    return f"{line}: {', '.join(failed)} failed" if failed else f"{line}: no check failed"


def render_text(report: dict[str, Any]) -> str:
    """One line per check (mark, name, figures) and its fix under it."""
    where = (
        f"on the MCU at {report['target']} (no daemon, no cameras)"
        if report["mode"] == "port"
        else f"through the daemon at {report['target']} ({report['backend']} backend)"
    )
    window = report["window"].get("seconds")
    lines = [
        f"rig hardware check {where}" + (f"; window {window:g} s" if window else ""),
        f"strobe inputs: {report['strobe_inputs']}",
    ]
    for check in report["checks"]:
        lines.append(f"{mark(check):<11} {check['name']}: {check['summary']}")
        if check["fix"]:
            lines.append(f"{'':<11} fix: {check['fix']}")
    lines.append(verdict(report))
    return "\n".join(lines)


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _table(rows: list[tuple[str, Any]]) -> str:
    body = "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in rows)
    return f"<table>{body}</table>"


def _pre(value: Any) -> str:
    return f"<pre>{_e(json.dumps(value, indent=2, sort_keys=True, default=str))}</pre>"


def render_html(report: dict[str, Any]) -> str:
    """A self-contained page: inline CSS, no scripts, no external assets; every string escaped."""
    software = report.get("software") or {}
    mcu = report.get("mcu") or {}
    result = "PASS" if report["ok"] else "FAIL"
    title = f"rig hardware check on {software.get('host', '?')}: {result}"
    rows = []
    for check in report["checks"]:
        status = check["status"]
        rows.append(
            f'<tr class="{_e(status)}"><td>{_e(mark(check))}</td><td>{_e(check["name"])}</td>'
            f"<td>{_e(check['summary'])}</td><td>{_e(check['fix'])}</td></tr>"
        )
    figures = "".join(
        f"<details><summary>{_e(check['name'])}</summary>{_pre(check['measured'])}</details>"
        for check in report["checks"]
    )
    facts = [
        ("host", software.get("host", "")),
        ("platform", software.get("platform", "")),
        ("python", software.get("python", "")),
        ("rsgs-rig", software.get("rsgs_rig", "")),
        ("depthai", software.get("depthai", "")),
        ("firmware", mcu.get("firmware_version", "")),
        ("protocol", mcu.get("protocol_version", "")),
        ("MCU port", mcu.get("port", "")),
        ("mode", f"{report['mode']} ({report['target']})"),
        ("backend", report.get("backend", "")),
        ("calibration in force", report.get("calibration_id", "")),
        ("sessions root", report.get("data_root", "")),
        ("strobe inputs", report["strobe_inputs"]),
        ("started", report["started_utc"]),
        ("finished", report["finished_utc"]),
        ("options", json.dumps(report["options"])),
    ]
    config = report.get("config")
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{_e(title)}</title><style>{PAGE_STYLE}</style></head><body>"
        f"<h1>{_e(title)}</h1>"
        f'<p class="verdict {"pass" if report["ok"] else "fail"}">{_e(verdict(report))}</p>'
        "<h2>Checks</h2><table><tr><th>result</th><th>check</th><th>measured</th><th>fix</th></tr>"
        + "".join(rows)
        + "</table><h2>Host, versions, run</h2>"
        + _table(facts)
        + "<h2>Figures of each check</h2>"
        + figures
        + "<h2>Window</h2>"
        + _pre(report.get("window"))
        + "<h2>Capture write rate (from the config)</h2>"
        + _pre(report.get("capture_write"))
        + "<h2>MCU</h2>"
        + _pre(mcu)
        + "<h2>Config in force</h2>"
        + (_pre(config) if config is not None else "<p>none (--port: no rig config)</p>")
        + "</body></html>\n"
    )


def write_report(directory: Path, report: dict[str, Any]) -> list[Path]:
    """Write result.json and report.html into ``directory``; return their paths."""
    directory.mkdir(parents=True, exist_ok=True)
    result, page = directory / RESULT_FILE, directory / REPORT_FILE
    result.write_text(json.dumps(report, indent=2, default=str) + "\n", encoding="utf-8")
    page.write_text(render_html(report), encoding="utf-8")
    return [result, page]
