"""Issue 19 (dataset side): a session from another machine is only read, only inside itself,
and every bad input is a one-line error (exit status 2) or a skipped pair with its reason.

Each test is one reproduction of the issue, through the ``rig`` command line.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from tests.dataset_support import (
    assert_clear,
    edit_manifest,
    edit_session_json,
    record_session,
    rig,
    snapshot,
)


def test_1_export_writes_nothing_outside_out_whatever_the_session_id(tmp_path: Path) -> None:
    session = record_session(tmp_path / "data")
    out = tmp_path / "a" / "b" / "c" / "d" / "OUT"
    for hostile in ("../../../../OUTSIDE/ESCAPED", str(tmp_path / "ABSOLUTE")):
        edit_session_json(session, session_id=hostile)
        before = snapshot(tmp_path)
        result = rig("export", session, "--layout", "bsrsc", "--out", out)
        assert_clear(result, 2)
        assert "session.json" in result.stderr and "session_id" in result.stderr
        assert f"set it to {session.name!r}" in result.stderr  # the fix
        assert snapshot(tmp_path) == before  # not even OUT was created


def test_2_force_removes_only_the_previous_export_never_a_source_session(tmp_path: Path) -> None:
    session = record_session(tmp_path / "data")
    library = tmp_path / "L"
    assert_clear(rig("export", session, "--layout", "bsrsc", "--out", library), 0)
    copied = library / "sessions" / session.name
    shutil.copytree(session, copied)
    before = snapshot(library)
    refused = rig("export", copied, "--layout", "bsrsc", "--out", library, "--force")
    assert_clear(refused, 1)
    assert "holds the session" in refused.stderr
    assert snapshot(library) == before  # the session, and the export, untouched

    (library / "notes.txt").write_text("mine")  # not the export's: --force keeps it
    assert_clear(rig("export", session, "--layout", "index", "--out", library, "--force"), 0)
    assert (library / "notes.txt").read_text() == "mine"
    assert snapshot(copied) == snapshot(session)
    assert not list(library.glob("anchor_*"))  # the bsrsc export's files and folders are gone

    manifest = json.loads((library / "export-manifest.json").read_text())
    manifest["files"]["../outside.txt"] = {"bytes": 1, "sha256": ""}
    (library / "export-manifest.json").write_text(json.dumps(manifest))
    (tmp_path / "outside.txt").write_text("not yours")
    before = snapshot(tmp_path)
    tampered = rig("export", session, "--layout", "index", "--out", library, "--force")
    assert_clear(tampered, 1)
    assert "nothing was removed" in tampered.stderr
    assert snapshot(tmp_path) == before


def test_3_repair_moves_nothing_through_a_symlink(tmp_path: Path) -> None:
    session = record_session(tmp_path / "data")
    outside = tmp_path / "outside"
    outside.mkdir()
    (session / "orphans").symlink_to(outside)
    (session / "pairs" / "stray.txt").write_text("stray")
    repaired = rig("session", "verify", session, "--repair")
    assert_clear(repaired, 2)
    assert "orphans" in repaired.stderr and "symbolic link" in repaired.stderr
    assert not any(outside.iterdir()) and (session / "pairs" / "stray.txt").exists()

    session = record_session(tmp_path / "data2")
    (outside / "precious.txt").write_text("precious")
    (session / "raw").symlink_to(outside)
    checked = rig("session", "verify", session)
    assert_clear(checked, 1)
    assert "symlink: 'raw'" in checked.output and "FAILED" in checked.output
    assert_clear(rig("session", "verify", session, "--repair"), 1)
    assert (outside / "precious.txt").read_text() == "precious"
    assert not (session / "orphans").exists()


@pytest.mark.parametrize("how", ["relative", "absolute", "symlink"])
def test_4_qa_report_and_export_read_no_file_outside_the_session(tmp_path: Path, how: str) -> None:
    session = record_session(tmp_path / "data")
    secret = tmp_path / "secret.tif"
    shutil.copy(session / "pairs" / "000001_rs.tif", secret)  # a valid image: it would be read
    if how == "symlink":
        (session / "pairs" / "000000_rs.tif").unlink()
        (session / "pairs" / "000000_rs.tif").symlink_to(secret)
    else:
        target = "../../secret.tif" if how == "relative" else str(secret)
        as_recorded = (
            "(rs_bytes, rs_crc32) = (SELECT rs_bytes, rs_crc32 FROM pairs WHERE pair_index=1)"
        )
        edit_manifest(
            session, f"UPDATE pairs SET rs_path=?, {as_recorded} WHERE pair_index=0", target
        )
    qa = rig("qa", session, "--workers", "1")
    assert_clear(qa, 1)
    assert "skipped: " in qa.stderr and "pair 0 rs_path" in qa.stderr
    report = rig("report", session, "--out", tmp_path / "report", "--workers", "1")
    assert_clear(report, 1)
    assert "pair 0 rs_path" in (tmp_path / "report" / "index.html").read_text()
    export = rig("export", session, "--layout", "bsrsc", "--out", tmp_path / "out")
    assert_clear(export, 1)
    index = (tmp_path / "out" / "index.jsonl").read_text()
    assert "secret" not in index
    assert sorted(json.loads(line)["pair_index"] for line in index.splitlines()) == [1, 2, 3]
    manifest = json.loads((tmp_path / "out" / "export-manifest.json").read_text())
    assert [entry["pair_index"] for entry in manifest["skipped"]] == [0]


def _truncate_rs(session: Path, n_bytes: int) -> None:
    path = session / "pairs" / "000000_rs.tif"
    path.write_bytes(path.read_bytes()[:n_bytes])


@pytest.mark.parametrize("n_bytes", [162, 0])
def test_9_a_truncated_tiff_is_a_skipped_pair_or_a_clear_error(
    tmp_path: Path, n_bytes: int
) -> None:
    session = record_session(tmp_path / "data")
    _truncate_rs(session, n_bytes)
    for args, code in (
        (("qa", session, "--workers", "1"), 1),
        (("export", session, "--layout", "bsrsc", "--out", tmp_path / "out"), 1),
        (("report", session, "--out", tmp_path / "report", "--workers", "1"), 1),
    ):
        result = rig(*args)
        assert_clear(result, code)
        assert f"is {n_bytes} bytes, the manifest says" in result.stderr
    pair = (session / "pairs" / "000000_rs.tif", session / "pairs" / "000000_gs.tif")
    anchor = rig("qa", "anchor", *pair)
    assert_clear(anchor, 2)
    assert "000000_rs.tif" in anchor.stderr and "cannot read" in anchor.stderr


@pytest.mark.timeout(30)
def test_9_qa_anchor_refuses_a_fifo_instead_of_hanging(tmp_path: Path) -> None:
    session = record_session(tmp_path / "data")
    os.mkfifo(tmp_path / "pipe.png")
    anchor = rig("qa", "anchor", tmp_path / "pipe.png", session / "pairs" / "000000_gs.tif")
    assert_clear(anchor, 2)
    assert "pipe.png" in anchor.stderr and "not a regular file" in anchor.stderr


def test_9_a_garbled_stop_record_is_a_clear_error(tmp_path: Path) -> None:
    session = record_session(tmp_path / "data")
    edit_session_json(session, stop="garbage")
    verified = rig("session", "verify", session)
    assert_clear(verified, 1)
    assert "\"stop\" is 'garbage'" in verified.output and "set it to null" in verified.output
    for args in (("report", session, "--out", tmp_path / "r"),
                 ("export", session, "--layout", "index", "--out", tmp_path / "o")):  # fmt: skip
        result = rig(*args)
        assert_clear(result, 2)
        assert "session.json" in result.stderr and "set it to null" in result.stderr


def test_9_an_event_detail_that_is_not_json_is_a_clear_error(tmp_path: Path) -> None:
    session = record_session(tmp_path / "data")
    edit_manifest(
        session, "INSERT INTO events (host_time_ns, kind, detail_json) VALUES (1, 'pause', 'x{')"
    )
    report = rig("report", session, "--out", tmp_path / "r", "--workers", "1")
    assert_clear(report, 2)
    assert "manifest.sqlite" in report.stderr and "detail_json 'x{'" in report.stderr
    assert "detail_json 'x{'" in rig("session", "verify", session).output


@pytest.mark.parametrize("path", ["pairs/a\0b.tif", "a" * 5000])
def test_9_a_manifest_path_with_nul_or_5000_characters(tmp_path: Path, path: str) -> None:
    session = record_session(tmp_path / "data")
    edit_manifest(session, "UPDATE pairs SET rs_path = ? WHERE pair_index = 2", path)
    verified = rig("session", "verify", session)
    assert_clear(verified, 1)
    assert "manifest: pair 2 rs_path" in verified.output
    assert len(max(verified.output.splitlines(), key=len)) < 400  # the value is shown cut
    listed = rig("session", "pairs", session, "--json")
    assert_clear(listed, 1)
    assert len(listed.stdout.splitlines()) == 3 and "skipped: pair 2 rs_path" in listed.stderr


def test_9_a_session_id_of_5000_characters(tmp_path: Path) -> None:
    session = record_session(tmp_path / "data")
    long_id = "x" * 5000
    for command in ("verify", "pairs"):
        result = rig("session", command, long_id, "--data-root", tmp_path / "data")
        assert_clear(result, 2)
        assert "5000 characters" in result.stderr
    edit_session_json(session, session_id=long_id)
    assert_clear(rig("session", "verify", session), 1)
    listed = rig("session", "pairs", session)
    assert_clear(listed, 2)
    assert "5000 characters" in listed.stderr and len(listed.stderr) < 600


def test_10_session_list_shows_terminal_escapes_escaped(tmp_path: Path) -> None:
    session = record_session(tmp_path / "data")
    edit_session_json(session, session_id="evil\x1b]0;pwned\x07\x1b[2J")
    os.rename(session, tmp_path / "data" / "odd\x1b[31mname")
    for args in ((), ("--json",)):
        listed = rig("session", "list", "--data-root", tmp_path / "data", *args)
        assert_clear(listed, 0)
        assert "\x1b" not in listed.output and "\x07" not in listed.output
        assert "odd\\x1b[31mname" in listed.output or "odd\\u001b[31mname" in listed.output


def test_11_altered_pixels_are_skipped_with_their_reason(tmp_path: Path) -> None:
    session = record_session(tmp_path / "data")
    path = session / "pairs" / "000002_rs.tif"
    data = bytearray(path.read_bytes())
    data[-10] ^= 0xFF  # a pixel, in place: same size, different crc32
    path.write_bytes(bytes(data))
    assert_clear(rig("session", "verify", session), 1)
    for args in (("qa", session, "--workers", "1"),
                 ("export", session, "--layout", "fastec", "--out", tmp_path / "o"),
                 ("report", session, "--out", tmp_path / "r", "--workers", "1")):  # fmt: skip
        result = rig(*args)
        assert_clear(result, 1)
        assert "pair 2 rs_path 'pairs/000002_rs.tif': its crc32 differs" in result.stderr
    manifest = json.loads((tmp_path / "o" / "export-manifest.json").read_text())
    assert [entry["pair_index"] for entry in manifest["skipped"]] == [2]


def test_9_a_pair_without_trigger_index_starts_a_new_sequence(tmp_path: Path) -> None:
    session = record_session(tmp_path / "data", pairs=10)  # anchor 0: triggers 0, 3, 6, 9
    edit_manifest(session, "UPDATE pairs SET rs_trigger_index = NULL WHERE pair_index = 6")
    assert_clear(rig("export", session, "--layout", "index", "--out", tmp_path / "out"), 0)
    rows = [
        json.loads(line) for line in (tmp_path / "out" / "index.jsonl").read_text().splitlines()
    ]
    assert len({r["sequence"] for r in rows if r["anchor_fraction"] == 0.0}) == 3
