"""Through the CLI on the simulated rig: `--pairs N` records N; raw RS frames stored once."""

from __future__ import annotations

from collections import Counter

import pytest

from capture_sessions import open_session, verify
from rig.testing.sim_rig import SimRig


# Three GS frames per RS frame: at 10 fps with the mono GS the simulator renders them in real
# time on a loaded 2-core machine (at 30 fps with colour it would need three cores).
@pytest.mark.sim_rig("capture.fps=10", "sim.gs.colour=false")
def test_pairs_n_records_exactly_n_with_one_raw_rs_file_per_trigger(sim_rig: SimRig) -> None:
    session_dir = sim_rig.record(
        "--scene", "exact", "--anchors", "0,0.3,0.6", "--mode", "per_frame", "--raw",
        "--pairs", "60",
    )  # fmt: skip
    session = open_session(session_dir)
    records = list(session.pairs())
    assert len(records) == 60 and session.stop_record()["pairs_recorded"] == 60
    triggers = Counter(r["rs_trigger_index"] for r in records)
    assert max(triggers.values()) == 3  # three anchors per RS frame
    raw_rs = sorted(p.name for p in (session_dir / "raw").glob("*_rs.tif"))
    assert len(raw_rs) == len(triggers) < len(records)  # one per RS trigger, not per pair
    for record in records:
        assert record["raw_rs_path"] == f"raw/t{record['rs_trigger_index']:06d}_rs.tif"
    assert len(list((session_dir / "raw").glob("*_gs.tif"))) == 60  # one per GS trigger
    drops = list(session.drops())
    fired = max([*triggers, *(d["rs_trigger_index"] for d in drops)]) + 1
    assert len(records) + len(drops) <= 3 * fired  # the rest are counted drops
    report = verify(session_dir, decode_images=True)
    assert report.ok and not report.problems, report.problems


def test_pairs_n_records_exactly_n_without_raw(sim_rig: SimRig) -> None:
    session_dir = sim_rig.record("--scene", "exact", "--anchors", "0,0.25,0.5", "--pairs", "20")
    assert open_session(session_dir).pair_count() == 20
