"""`rig sim truth`, `rig sim calibration` and `rig sim render` through the real CLI."""

from __future__ import annotations

import json

import cv2
import numpy as np
import OpenImageIO as oiio

from calibration.model import RigCalibration
from capture_sessions import PAIR_RECORD_FIELDS, open_session
from rig.backends.sim.dataset import TRUTH_KEY
from rig.testing.cli import run_rig
from rig.testing.sim_rig import SIM_CONFIG
from tests.test_recorder import images, make_recorder, timing

PAN = [  # a steady pan starting at the first trigger: per-row displacement is linear
    "--set",
    "sim.trajectory.kind=constant",
    "--set",
    "sim.trajectory.t0_us=1000000.0",
    "--set",
    "sim.trajectory.angular_velocity_deg_s=[0.0, 120.0, 0.0]",
]


def test_truth_json_reflects_overrides() -> None:
    result = run_rig(
        "sim",
        "truth",
        "--config",
        str(SIM_CONFIG),
        "--set",
        "sim.rs.line_time_us=18.7",
        "--set",
        "sim.gs.trigger_latency_us=31.5",
        "--json",
    )
    assert result.returncode == 0, result.stderr
    truth = json.loads(result.stdout)
    assert truth["rs"]["line_time_us"] == 18.7
    assert truth["gs"]["trigger_latency_us"] == 31.5
    assert truth["rs"]["readout_direction"] == "top_down"
    h = np.array(truth["true_homography_gs_to_rs"])
    assert np.linalg.det(h[:2, :2]) < 0  # mirrored through the beam splitter


def test_bad_override_is_refused_with_the_key() -> None:
    result = run_rig("sim", "truth", "--set", "sim.rs.line_tme_us=18.7")
    assert result.returncode != 0
    assert "unknown key sim.rs.line_tme_us" in result.stderr and "line_time_us" in result.stderr


def test_calibration_is_written_once(tmp_path) -> None:
    out = tmp_path / "cal.json"
    result = run_rig("sim", "calibration", "--set", "sim.rs.line_time_us=21.5", "--out", str(out))
    assert result.returncode == 0, result.stderr
    calibration = RigCalibration.load(out)
    assert calibration.timing.line_time_us == 21.5 and calibration.method == "simulator truth"
    again = run_rig("sim", "calibration", "--out", str(out))
    assert again.returncode != 0 and "--force" in again.stderr


def _row_displacement(rs_gray: np.ndarray, gs_gray: np.ndarray, band: int = 24) -> np.ndarray:
    """Horizontal shift of GS against RS per band of rows (phase correlation)."""
    window = cv2.createHanningWindow(rs_gray.shape[::-1], cv2.CV_32F)
    shifts = []
    for top in range(0, rs_gray.shape[0] - band + 1, band // 2):
        a = rs_gray[top : top + band].astype(np.float32)
        b = gs_gray[top : top + band].astype(np.float32)
        (dx, _), _ = cv2.phaseCorrelate(a, b, window[top : top + band])
        shifts.append((top + band / 2 - 0.5, dx))
    return np.array(shifts)


def _robust_line(points: np.ndarray) -> tuple[float, float]:
    """Line fit dropping the worst point while it is off by more than 2 px (wrapped bands)."""
    keep = np.ones(len(points), bool)
    while True:
        slope, intercept = np.polyfit(points[keep, 0], points[keep, 1], 1)
        residual = np.where(keep, np.abs(points[:, 1] - slope * points[:, 0] - intercept), 0)
        if residual.max() < 2.0:
            break
        keep[residual.argmax()] = False
    assert keep.sum() >= 0.8 * len(points)
    return slope, intercept


def test_render_writes_aligned_pairs_with_true_anchor(tmp_path) -> None:
    out = tmp_path / "syn"
    result = run_rig(
        "sim",
        "render",
        "--out",
        str(out),
        "--anchors",
        "0,0.5,1",
        "--pairs",
        "3",
        "--set",
        "sim.rs.noise_sigma_dn=0",
        "--set",
        "sim.gs.noise_sigma_dn=0",
        *PAN,
    )
    assert result.returncode == 0, result.stderr
    records = [json.loads(line) for line in (out / "pairs.jsonl").read_text().splitlines()]
    assert [r["anchor_fraction"] for r in records] == [0.0, 0.5, 1.0]
    for record in records:
        for key in (
            "rs_path",
            "gs_path",
            "width",
            "height",
            "anchor_fraction",
            "anchor_row_output",
        ):
            assert key in record
        # An independent reader (OpenImageIO) sees the sizes the record claims.
        rs = oiio.ImageBuf(str(out / record["rs_path"]))
        assert (rs.spec().width, rs.spec().height) == (record["width"], record["height"])
        rs_gray = cv2.cvtColor(rs.get_pixels(oiio.UINT8), cv2.COLOR_RGB2GRAY)
        gs_gray = oiio.ImageBuf(str(out / record["gs_path"])).get_pixels(oiio.UINT8)[..., 0]
        shifts = _row_displacement(rs_gray, gs_gray)
        # Per-row displacement crosses zero at the anchor row (docs/timing-model.md,
        # "Checking an anchor from the pixels").
        slope, intercept = _robust_line(shifts)
        zero_row = -intercept / slope
        assert abs(zero_row - record["anchor_row_output"]) < 6.0, (zero_row, record)
        assert abs(slope) * record["height"] > 5  # the pan really skews the RS image
        # The mid-exposure of the anchor row equals the GS mid-exposure (the truth).
        row_times = np.array(record["truth"]["row_mid_exposure_us"])
        anchor_time = np.interp(record["anchor_row_output"], np.arange(len(row_times)), row_times)
        assert abs(anchor_time - record["truth"]["gs_mid_exposure_us"]) < 0.01


def test_render_records_have_the_recorded_pair_record_keys(tmp_path) -> None:
    out = tmp_path / "syn"
    result = run_rig("sim", "render", "--out", str(out), "--anchors", "0,0.5", "--pairs", "2")
    assert result.returncode == 0, result.stderr
    rendered = [json.loads(line) for line in (out / "pairs.jsonl").read_text().splitlines()]
    rec = make_recorder(tmp_path / "sessions", raw=True)
    for i in range(2):
        rs, gs = images(i)
        rec.append(timing(i), rs, gs, rs, gs)
    rec.close("pairs reached", normal=True)
    recorded = list(open_session(rec.session_dir).pairs())

    for sim_record, session_record in zip(rendered, recorded, strict=True):
        assert list(sim_record) == [*session_record, TRUTH_KEY]
        for f in PAIR_RECORD_FIELDS:  # same value types too (extras may be null)
            for value in (sim_record[f.name], session_record[f.name]):
                assert type(value) is f.value_type or (f.extra and value is None), (f, value)
        assert (out / sim_record["raw_gs_path"]).is_file()
