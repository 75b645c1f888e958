"""The ``rig`` command line. Heavy modules are imported inside commands, so that
``rig --help`` and ``rig mcu ping`` start in a fraction of a second."""

from __future__ import annotations

import click

from rig import __version__
from rig.cli.calibrate import calibrate
from rig.cli.camera import camera
from rig.cli.doctor import doctor
from rig.cli.export import export
from rig.cli.firmware import firmware
from rig.cli.hardware import hardware
from rig.cli.mcu import mcu
from rig.cli.options import FullHelpGroup
from rig.cli.preview import preview
from rig.cli.qa import qa
from rig.cli.report import report
from rig.cli.session import daemon, session, status
from rig.cli.sim import sim
from rig.cli.synth import synth


@click.group(cls=FullHelpGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(version=__version__)
def main() -> None:
    """Capture-rig controller for collocated rolling-shutter / global-shutter cameras.

    The rig's sync MCU triggers both cameras; the delay between the RS and the GS
    trigger selects the anchor row. Start with `rig mcu info --port PORT` to check the
    MCU, or `rig sim mcu` for a simulated one.
    """


for command in (
    daemon,
    status,
    session,
    sim,
    mcu,
    preview,
    camera,
    calibrate,
    firmware,
    qa,
    export,
    report,
    synth,
    doctor,
    hardware,
):
    main.add_command(command)


if __name__ == "__main__":
    main()
