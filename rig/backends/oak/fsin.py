"""FSIN wiring of an OAK board: which sockets share a trigger net, and what collides.

Facts in docs/hardware.md, "FSIN (frame sync) wiring".
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from rig.backends.base import ConfigurationRefusedError, TriggerMode

if TYPE_CHECKING:
    from rig.backends.oak.planning import DepthaiCameraPlan

# OAK-FFC-4P (board "DD2090"): CAM_A/CAM_D share the FSIN_4LANE net, CAM_B/CAM_C FSIN_2LANE.
# A MyriadX GPIO (FSIN_MODE_SELECT) ties the two nets together when high: GPIO 6 up to R5,
# GPIO 38 from R6 (pulled up, i.e. tied, by default on R7); FSIN_2LANE = GPIO 41 = COM_AUX_IO2,
# FSIN_4LANE = GPIO 40 up to R5 / 42 from R6 (docs/hardware.md).
FFC4P_BOARD_NAME = "DD2090"
FSIN_GROUPS = {
    "CAM_A": "FSIN_4LANE",
    "CAM_D": "FSIN_4LANE",
    "CAM_B": "FSIN_2LANE",
    "CAM_C": "FSIN_2LANE",
}
FSIN_NET_NOTES = {
    "FSIN_4LANE": "net FSIN_4LANE, MyriadX GPIO 40 up to R5 / GPIO 42 from R6",
    "FSIN_2LANE": "net FSIN_2LANE, MyriadX GPIO 41 = COM_AUX_IO2",
}


def fsin_group(socket: str) -> str:
    """FSIN net a socket's sensor is wired to on the OAK-FFC-4P (else the socket itself)."""
    return FSIN_GROUPS.get(socket, socket)


def parse_board_revision(board_rev: str) -> int | None:
    """Revision number from an EEPROM board revision such as "R7M1E7" (None if unparsable)."""
    if len(board_rev) >= 2 and board_rev[0] == "R" and board_rev[1].isdigit():
        return int(board_rev[1])
    return None


def fsin_split_gpio(board_revision: int) -> int:
    """MyriadX GPIO that ties FSIN_4LANE to FSIN_2LANE on an OAK-FFC-4P of this revision."""
    return 6 if board_revision <= 5 else 38


def check_fsin_wiring(
    plans: list[DepthaiCameraPlan], board_name: str, board_revision: int | None, split: bool
) -> list[str]:
    """Refuse camera plans whose external triggers would reach each other's sensors.

    Two triggered sensors on one FSIN net get each other's pulses; on an OAK-FFC-4P the two
    nets are tied unless ``split`` (FSIN_MODE_SELECT driven low at boot) is configured. An
    unknown board (``board_name`` "": its EEPROM could not be read) is neither refused nor
    passed: the returned warnings say so, and ``rig doctor`` decides by measurement.
    """
    triggered = [p for p in plans if p.trigger_mode is not TriggerMode.FREE_RUN]
    for i, first in enumerate(triggered):
        for second in triggered[i + 1 :]:
            if fsin_group(first.socket) == fsin_group(second.socket):
                raise ConfigurationRefusedError(
                    f"{first.socket} and {second.socket} share the FSIN net "
                    f"{fsin_group(first.socket)}, so each would see the other's trigger "
                    "pulses; put the RS on CAM_A or CAM_D and the GS on CAM_B or CAM_C"
                )
    if len(triggered) < 2 or split:
        return []
    if board_name == FFC4P_BOARD_NAME:
        rev = "<R number on the board>" if board_revision is None else board_revision
        raise ConfigurationRefusedError(
            "OAK-FFC-4P: FSIN_4LANE and FSIN_2LANE may be tied together (FSIN_MODE_SELECT, "
            "GPIO 6 up to R5, GPIO 38 from R6, pulled up on R7); set "
            f"rig.oak_ffc4p_board_revision = {rev} in the rig config so the backend drives it low"
        )
    if not board_name:
        return [
            "the OAK's board name is unknown (its EEPROM could not be read), so whether the "
            "RS and GS FSIN nets are split is unknown; on an OAK-FFC-4P set "
            "rig.oak_ffc4p_board_revision, and run rig doctor (it measures whether each "
            "camera follows its own trigger line)"
        ]
    return []
