"""Error types of the MCU link. Every decoder and link failure is one of these."""

from __future__ import annotations


class ProtocolError(Exception):
    """Base class of every error raised by the protocol and the link."""


class FrameError(ProtocolError):
    """A frame on the wire could not be decoded (bad COBS, bad CRC, bad length)."""


class MessageError(ProtocolError):
    """A frame decoded but its payload is not a valid message (unknown type, bad size)."""


class LinkError(ProtocolError):
    """The link to the MCU failed: port missing, silent, or not speaking the protocol."""


class LinkTimeoutError(LinkError):
    """A command was not acknowledged within its deadline despite retransmission."""


class DeviceProtocolError(LinkError):
    """The device answers, but not as the protocol says (wrong firmware, or a faulty device)."""


class IncompatibleProtocolError(LinkError):
    """The MCU speaks a protocol version this host does not support."""


class McuResetError(LinkError):
    """The MCU reset (its boot id changed or its event stream restarted).

    The MCU lost its schedule and counters; the host must handshake again and re-apply
    whatever it had configured.
    """

    def __init__(self, message: str, old_boot_id: int, new_boot_id: int | None) -> None:
        super().__init__(message)
        self.old_boot_id = old_boot_id
        self.new_boot_id = new_boot_id


class NackError(ProtocolError):
    """The MCU refused a command; ``code`` says why, ``field_index``/``value``/``limit`` where."""

    def __init__(self, message: str, code: int, field_index: int, value: int, limit: int):
        super().__init__(message)
        self.code = code
        self.field_index = field_index
        self.value = value
        self.limit = limit
