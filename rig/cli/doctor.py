"""``rig doctor``: the bring-up checklist of the live rig, through the daemon."""

from __future__ import annotations

import json
import sys

import click

from rig.cli.options import json_option, socket_option
from rig.cli.progress import call_daemon_with_bar

DOCTOR_TIMEOUT_S = 120.0


def check_mark(check: dict) -> str:
    """``pass``, ``HOST`` (the host could not keep up: not the rig's fault) or ``FAIL``."""
    if check["ok"]:
        return "pass"
    return "HOST" if check.get("host") else "FAIL"


def measured_text(measured: dict, prefix: str = "") -> str:
    """A check's figures as ``name value, name value``; nested figures as ``group.name``."""
    parts = []
    for name, value in measured.items():
        if isinstance(value, dict):
            parts.append(measured_text(value, f"{prefix}{name}."))
        elif isinstance(value, list | tuple):
            parts.append(f"{prefix}{name} {'/'.join(str(v) for v in value) or '-'}")
        else:
            parts.append(f"{prefix}{name} {value}")
    return ", ".join(part for part in parts if part)


def summary_line(checks: list[dict]) -> str:
    """The checklist's last line: all passed, only the host's failures, or rig faults."""
    failed = [check for check in checks if not check["ok"]]
    host = [check for check in failed if check.get("host")]
    if not failed:
        return "all checks passed"
    if len(host) == len(failed):
        return (
            "no wiring fault found, but the host could not keep up ([HOST] checks): close other "
            "programs and re-run rig doctor"
        )
    also = f"; {len(host)} of them because the host could not keep up ([HOST])" if host else ""
    return f"some checks failed{also}"


@click.command("doctor")
@socket_option()
@json_option()
def doctor(socket_path: str | None, as_json: bool) -> None:
    """Check the MCU, cameras, trigger and strobe wiring, LED, drops; exit 1 if any fails.

    Each check prints pass/fail, what it measured and, when it fails, the fix. A check
    marked HOST failed because the host could not keep up (busy CPU, late or lost frames),
    not because of the wiring. The daemon drives the MCU for a few seconds (no session may
    be recording).
    """
    if not as_json:
        click.echo("probing the rig (the MCU, both cameras, the LED: about 10 s)...", err=True)
    reply = call_daemon_with_bar(
        socket_path, "doctor", description="rig doctor", timeout_s=DOCTOR_TIMEOUT_S
    )
    report = {"ok": reply["passed"], "checks": reply["checks"]}
    if as_json:
        click.echo(json.dumps(report))
    else:
        for check in report["checks"]:
            click.echo(f"[{check_mark(check)}] {check['name']}: {measured_text(check['measured'])}")
            if check["fix"]:
                click.echo(f"       fix: {check['fix']}")
        click.echo(summary_line(report["checks"]))
    if not report["ok"]:
        sys.exit(1)
