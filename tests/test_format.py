"""docs/dataset.md documents exactly the format that capture_sessions.format declares."""

from __future__ import annotations

import json
import re
from pathlib import Path

from capture_sessions import PAIR_RECORD_FIELDS
from capture_sessions.format import DROP_COLUMNS, FILE_ROLES, ROLE_CHANNELS, path_key
from tests.test_recorder import images, make_recorder, timing

DATASET_MD = Path(__file__).resolve().parent.parent / "docs" / "dataset.md"


def doc_table(heading: str) -> list[tuple[list[str], list[str]]]:
    """The first table after ``heading``: per row, the `names` of its first cell and its cells."""
    lines = DATASET_MD.read_text().splitlines()
    start = lines.index(heading)
    rows = []
    for line in lines[start + 1 :]:
        if line.startswith("|"):
            rows.append([cell.strip() for cell in line.strip("|").split("|")])
        elif rows:
            break
    assert len(rows) > 2, f"no table after {heading!r}"
    return [(re.findall(r"`([^`]+)`", cells[0]), cells) for cells in rows[2:]]


def test_pair_record_table_lists_every_field_in_order_with_type_and_unit() -> None:
    documented = []
    for names, (_, type_cell, meaning) in doc_table("## The pair record"):
        for name in names:
            documented.append(name)
            f = next((f for f in PAIR_RECORD_FIELDS if f.name == name), None)
            assert f is not None, f"docs/dataset.md documents {name!r}, the format has no such key"
            assert type_cell == f.value_type.__name__ + (" or null" if f.extra else ""), name
            if f.unit:
                assert re.search(rf"\b{f.unit}\b", meaning), (name, f.unit, meaning)
    assert documented == [f.name for f in PAIR_RECORD_FIELDS]


def test_session_json_table_lists_the_keys_a_session_has(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path)
    rec.append(timing(0), *images(0))
    rec.close("pairs reached", normal=True)
    document = json.loads((rec.session_dir / "session.json").read_text())
    written = set(document)
    written |= {f"{part}.{key}" for part in ("start", "stop") for key in document[part]}
    documented = {name for names, _ in doc_table("## session.json") for name in names}
    assert documented == written


def test_drops_table_lists_the_drop_columns() -> None:
    table = doc_table("`drops`: a trigger that produced no pair.")
    assert [name for names, _ in table for name in names] == [c.name for c in DROP_COLUMNS]


def test_every_file_role_has_a_record_key_and_channel_rule() -> None:
    keys = [f.name for f in PAIR_RECORD_FIELDS]
    assert all(path_key(role) in keys for role in FILE_ROLES)
    assert set(ROLE_CHANNELS) == set(FILE_ROLES)
