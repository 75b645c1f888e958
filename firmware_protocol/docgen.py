"""Generates the message tables of docs/protocol.md from :mod:`firmware_protocol.messages`.

The tables sit between two marker comments in the document; ``make vectors`` rewrites
them and the tests fail when the document and the code disagree.
"""

from __future__ import annotations

import struct
from pathlib import Path

from .messages import HEADER_SIZE, MESSAGE_CLASSES, McuErrorCode, NackCode, body_size

DOC_PATH = Path(__file__).resolve().parent.parent / "docs" / "protocol.md"
BEGIN = "<!-- BEGIN GENERATED MESSAGE TABLES (make vectors) -->"
END = "<!-- END GENERATED MESSAGE TABLES -->"
_C_TYPES = {
    "B": "u8",
    "H": "u16",
    "I": "u32",
    "Q": "u64",
    "b": "i8",
    "h": "i16",
    "i": "i32",
    "q": "i64",
}


def render_tables() -> str:
    """Markdown for every message layout plus the NACK and error code lists."""
    lines = ["| type | code | body bytes | meaning |", "|---|---|---|---|"]
    for mtype, cls in MESSAGE_CLASSES.items():
        counts = {f.count_field: f.array_max for f in cls.SPEC if f.array_max}
        size = str(body_size(cls))
        if counts:
            size += f" + 4 per array element (max {body_size(cls, **counts)})"
        lines.append(f"| {mtype.name} | 0x{mtype.value:02X} | {size} | {cls.DOC} |")
    for mtype, cls in MESSAGE_CLASSES.items():
        lines += ["", f"### {mtype.name} (0x{mtype.value:02X})", ""]
        if not cls.SPEC:
            lines.append("Empty body.")
            continue
        lines += ["| offset | field | type | unit | meaning |", "|---|---|---|---|---|"]
        offset = HEADER_SIZE
        for f in cls.SPEC:
            c_type = _C_TYPES[f.code]
            if f.array_max:
                c_type = f"{c_type}[{f.count_field}] (max {f.array_max})"
            lines.append(f"| {offset} | {f.name} | {c_type} | {f.unit} | {f.doc} |")
            if not f.array_max:
                offset += struct.calcsize("<" + f.code)
    lines += ["", "### NACK codes", "", "| code | name |", "|---|---|"]
    lines += [f"| {c.value} | {c.name} |" for c in NackCode]
    lines += ["", "### ERROR_EVENT codes", "", "| code | name |", "|---|---|"]
    lines += [f"| {c.value} | {c.name} |" for c in McuErrorCode]
    return "\n".join(lines)


def generated_section(text: str) -> str:
    """The text between the markers of a document."""
    start = text.index(BEGIN) + len(BEGIN)
    return text[start : text.index(END)].strip("\n")


def update_doc(path: Path = DOC_PATH) -> None:
    """Rewrite the generated section of ``path`` in place."""
    text = path.read_text()
    head = text[: text.index(BEGIN) + len(BEGIN)]
    tail = text[text.index(END) :]
    path.write_text(f"{head}\n{render_tables()}\n{tail}")
