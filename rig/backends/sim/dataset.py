"""Offline synthetic RS/GS pairs with exact ground truth (``rig sim render``).

No MCU and no real time: trigger times are computed, not produced. For pair ``i`` with
anchor fraction ``a`` the RS trigger is at ``i`` frame periods and the GS trigger at the
delay that puts the GS mid-exposure on output row ``a * (H_out - 1)`` (docs/timing-model.md,
Anchor formula), using the simulator's true timing. Both frames are registered to the output
geometry through the true calibration, so each pair is pixel-aligned like a dataset pair;
the raw mirrored GS frame is written beside it.

``pairs.jsonl`` holds one record per pair: the recorded sessions' pair record
(``capture_sessions.format``, docs/dataset.md; the raw GS frame under ``raw_gs_path``, no
raw RS frame), then under ``truth`` what only a simulator knows: per output row the true
mid-exposure time, the true GS mid-exposure and the true homography.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from calibration.geometry import output_crop, output_geometry
from calibration.registration import build_maps
from calibration.timing_model import gs_delay_for_row_us, output_row_to_sensor_row
from capture_sessions import PairRecord
from rig.backends.sim.cameras import SimWorld, render_config
from rig.backends.sim.render import Camera, render_gs, render_rs
from rig.backends.sim.rig import SimRigConfig, true_homography, truth_calibration
from rig.backends.sim.scene import build_scene
from rig.backends.sim.trajectory import trajectory_from_config
from rig.config import RigConfig

T0_US = 1_000_000.0  # scene time of the first RS trigger
TRUTH_KEY = "truth"  # the simulator's ground truth, after the pair record's keys


def write_png(path: Path, image: np.ndarray) -> None:
    """Write an RGB or mono uint8 image losslessly as PNG (atomically)."""
    data = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    tmp = path.with_name(path.name + ".tmp.png")
    if not cv2.imwrite(str(tmp), data):
        raise OSError(f"could not write {path}")
    tmp.replace(path)


def render_dataset(
    rig_config: RigConfig,
    out_dir: Path,
    anchors: tuple[float, ...],
    n_pairs: int,
    progress: Callable[[int], None] = lambda _: None,
) -> Path:
    """Render ``n_pairs`` pairs cycling through ``anchors``; return the pairs.jsonl path."""
    sim = SimRigConfig.from_dict(rig_config.sim)
    for a in anchors:
        if not 0.0 <= a <= 1.0:
            raise ValueError(f"anchor fraction {a} is outside [0, 1]")
    world = SimWorld(build_scene(sim.scene), trajectory_from_config(sim.trajectory))
    rs_cam, gs_cam = Camera(render_config(sim.rs)), Camera(render_config(sim.gs))
    calibration = truth_calibration(sim)
    crop = output_crop(calibration, rig_config.capture.output_size, rig_config.capture.crop)
    geometry = output_geometry(calibration, crop, sim.rs.readout_direction)
    maps = build_maps(calibration, crop)
    timing = calibration.timing
    e_rs, e_gs = rig_config.cameras.rs.exposure_us, rig_config.cameras.gs.exposure_us
    period_us = 1e6 / rig_config.capture.fps
    h_out = crop.output_height_px
    sensor_rows = np.array([output_row_to_sensor_row(y, geometry) for y in range(h_out)])
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "pairs").mkdir(exist_ok=True)
    jsonl = out_dir / "pairs.jsonl"
    homography = true_homography(sim).tolist()
    with jsonl.open("w") as records:
        for i in range(n_pairs):
            fraction = anchors[i % len(anchors)]
            row_output = fraction * (h_out - 1)
            k = output_row_to_sensor_row(row_output, geometry)
            delay_us = gs_delay_for_row_us(k, timing, e_rs, e_gs)
            t_rs = T0_US + i * period_us
            t_gs = t_rs + delay_us
            rs_raw = render_rs(
                world.scene,
                world.trajectory,
                rs_cam,
                t_rs + sim.rs.trigger_latency_us,
                sim.rs.line_time_us,
                e_rs,
                sim.rs.readout_direction,
            )
            gs_raw = render_gs(
                world.scene,
                world.trajectory,
                gs_cam,
                t_gs + sim.gs.trigger_latency_us,
                e_gs,
                sim.gs.n_subframes,
            )
            rs_out, gs_out = maps.register(rs_raw, gs_raw)
            names = {kind: f"pairs/{i:06d}_{kind}.png" for kind in ("rs", "gs", "gs_raw")}
            for kind, image in (("rs", rs_out), ("gs", gs_out), ("gs_raw", gs_raw)):
                write_png(out_dir / names[kind], image)
            row_times = (
                t_rs + sim.rs.trigger_latency_us + sensor_rows * sim.rs.line_time_us + e_rs / 2
            )
            record = PairRecord(
                session_id=f"sim-render-{out_dir.name}",
                pair_index=i,
                rs_path=names["rs"],
                gs_path=names["gs"],
                width=crop.output_width_px,
                height=h_out,
                anchor_fraction=fraction,
                anchor_row_output=row_output,
                anchor_row_sensor=k,
                gs_delay_us_commanded=delay_us,
                gs_delay_us_achieved=delay_us,
                rs_trigger_time_us=t_rs,
                gs_trigger_time_us=t_gs,
                rs_exposure_us=e_rs,
                gs_exposure_us=e_gs,
                line_time_us=sim.rs.line_time_us,
                rs_frame_seq=i,
                gs_frame_seq=i,
                host_time_ns=0,
                calibration_id=calibration.calibration_id,
                scene=f"sim-{sim.trajectory.get('kind', '')}",
                rs_trigger_index=i,
                anchor_slot=i % len(anchors),
                raw_gs_path=names["gs_raw"],
            ).as_json()
            record[TRUTH_KEY] = {
                "homography_gs_to_rs": homography,
                "row_mid_exposure_us": row_times.tolist(),
                "gs_mid_exposure_us": t_gs + sim.gs.trigger_latency_us + e_gs / 2,
            }
            records.write(json.dumps(record) + "\n")
            progress(1)
    return jsonl
