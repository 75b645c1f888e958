"""``rig doctor``: the bring-up checklist of the live rig, through the daemon."""

from __future__ import annotations

import json
import sys

import click

from rig.cli.options import call_daemon, json_option, socket_option

DOCTOR_TIMEOUT_S = 120.0


@click.command("doctor")
@socket_option()
@json_option()
def doctor(socket_path: str | None, as_json: bool) -> None:
    """Check the MCU, cameras, trigger and strobe wiring, LED, drops; exit 1 if any fails.

    Each check prints pass/fail, what it measured and, when it fails, the fix. The daemon
    drives the MCU for a few seconds (no session may be recording).
    """
    reply = call_daemon(socket_path, "doctor", timeout_s=DOCTOR_TIMEOUT_S)
    report = {"ok": reply["passed"], "checks": reply["checks"]}
    if as_json:
        click.echo(json.dumps(report))
    else:
        for check in report["checks"]:
            mark = "pass" if check["ok"] else "FAIL"
            click.echo(f"[{mark}] {check['name']}: {json.dumps(check['measured'])}")
            if check["fix"]:
                click.echo(f"       fix: {check['fix']}")
        click.echo("all checks passed" if report["ok"] else "some checks failed")
    if not report["ok"]:
        sys.exit(1)
