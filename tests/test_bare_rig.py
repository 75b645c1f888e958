"""From a bare rig to the first session with the CLI alone (docs/calibration.md, The first
day with a new rig).

The daemon starts on an empty calibration store, on a simulated rig whose truth the host
does not know (line time, latencies and splitter rotation all off the defaults). The live
calibrate commands, with ``rig sim scene`` showing the board and then the LED, add the
parts one by one; the daemon reloads each; the first complete calibration records a
verified session. Every calibrated value is compared with ``rig sim truth --json``.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import numpy as np

from calibration.store import load_calibration
from rig.backends.sim.rig import SimRigConfig
from rig.testing.cli import PACKAGE_ROOT, RIG, rig_env, run_rig
from tests.test_calibration import true_mapping_error_px

SIM_CONFIG = PACKAGE_ROOT / "configs" / "sim.toml"
BARE_TRUTH = (  # what the simulated rig is; the host starts knowing none of it
    "sim.rs.line_time_us=37.3",
    "sim.rs.trigger_latency_us=83",
    "sim.gs.trigger_latency_us=41",
    "sim.gs.beam_splitter.rotation_deg=[1.0, -1.5, 2.0]",
)
# The simulated cameras render every frame on the host's CPU: at 15 fps they keep up on a
# loaded test machine (the walk-through in the docs runs at the config's 30 fps).
RIG_SETTINGS = ("capture.fps=15",)
BOARD_ARGS = (
    "--board-squares", "11x8", "--square-mm", "20", "--marker-mm", "15",
    "--dictionary", "DICT_5X5_250",
)  # fmt: skip
VIEWS = "15"


def _sets(items) -> list[str]:
    return [arg for item in items for arg in ("--set", item)]


def _ok(result: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert result.returncode == 0, result.stdout + result.stderr
    return result


def test_a_bare_rig_is_calibrated_from_nothing_and_records(tmp_path: Path) -> None:
    store = tmp_path / "calibrations"
    socket_path = tmp_path / "rig.sock"
    config_sets = [
        *BARE_TRUTH,
        *RIG_SETTINGS,
        f'rig.calibration="{store / "current.json"}"',
        f'rig.data_root="{tmp_path / "sessions"}"',
    ]
    config = ("--config", str(SIM_CONFIG), *_sets(config_sets))
    live = (*config, "--socket", str(socket_path), "--json")
    log_path = tmp_path / "daemon.log"
    with log_path.open("w") as log:
        daemon = subprocess.Popen(
            [*RIG, "daemon", *config, "--socket", str(socket_path)],
            stdout=log, stderr=subprocess.STDOUT, text=True, env=rig_env(),
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while "socket: " not in log_path.read_text() and time.monotonic() < deadline:
            assert daemon.poll() is None, log_path.read_text()
            time.sleep(0.1)
        socket = ("--socket", str(socket_path))

        # Nothing calibrated: status says what is missing, a session is refused with it.
        status = json.loads(_ok(run_rig("status", "--json", *socket)).stdout)
        assert status["calibration_id"] == ""
        assert "rig calibrate intrinsics --camera rs --live" in status["calibration_missing"]
        refused = run_rig("session", "start", "--scene", "x", "--pairs", "5", *socket)
        assert refused.returncode != 0 and status["calibration_missing"] in refused.stderr

        _ok(run_rig("sim", "scene", "board", *socket))
        for camera in ("rs", "gs"):
            out = _ok(
                run_rig(
                    "calibrate",
                    "intrinsics",
                    "--camera",
                    camera,
                    "--live",
                    VIEWS,
                    *BOARD_ARGS,
                    *live,
                    timeout=400,
                )  # fmt: skip
            )
            reloaded = json.loads(out.stdout)["in_force"]
            assert f"no {camera.upper()} intrinsics" not in reloaded["missing"]
        homography = json.loads(
            _ok(
                run_rig("calibrate", "homography", "--live", VIEWS, *BOARD_ARGS, *live, timeout=400)
            ).stdout
        )
        assert homography["in_force"]["missing"].count("no ") == 1  # only the timing left
        assert len(homography["distance_groups"]) == 2  # the board at two distances

        _ok(run_rig("sim", "scene", "led", *socket))
        timing = json.loads(
            _ok(run_rig("calibrate", "timing", "--live", *live, timeout=600)).stdout
        )
        assert timing["in_force"] and timing["missing"] == ""

        status = json.loads(_ok(run_rig("calibrate", "status", *live)).stdout)
        assert status["complete"] and status["calibration_id"] == timing["calibration_id"]
        required = [p for p in status["parts"] if not p["optional"]]
        assert [(p["present"], p["stale"]) for p in required] == [(True, "")] * 4
        assert [p["part"] for p in status["parts"] if not p["present"]] == ["imu"]  # optional

        _ok(run_rig("sim", "scene", "room", *socket))
        session = _ok(
            run_rig(
                "session",
                "start",
                "--scene",
                "first-day",
                "--pairs",
                "30",
                "--wait",
                *socket,
                timeout=180,
            )  # fmt: skip
        )
        session_dir = session.stdout.splitlines()[0].split(": ", 1)[1].strip()
        _ok(run_rig("session", "verify", session_dir))

        # Every calibrated value against the simulator's truth.
        truth = json.loads(_ok(run_rig("sim", "truth", "--json", *config)).stdout)
        calibration = load_calibration(store / "current.json")
        for camera in ("rs", "gs"):
            found, true = getattr(calibration, camera), truth[camera]["intrinsics"]
            assert abs(found.fx_px - true["fx_px"]) < 1.5, (camera, found, true)
            assert abs(found.fy_px - true["fy_px"]) < 1.5, (camera, found, true)
            assert abs(found.cx_px - true["cx_px"]) < 2.0, (camera, found, true)
            assert abs(found.cy_px - true["cy_px"]) < 2.0, (camera, found, true)
        sim_config = SimRigConfig.from_dict({k: v for k, v in truth.items() if k in (
            "mcu", "rs", "gs", "scene", "trajectory")})  # fmt: skip
        error = true_mapping_error_px(calibration, sim_config)
        assert np.sqrt(np.mean(error**2)) < 0.3, np.sqrt(np.mean(error**2))
        t = calibration.timing
        line_time = truth["rs"]["line_time_us"]
        assert abs(t.line_time_us - line_time) < 0.002 * line_time, t
        assert abs(t.rs_latency_us - truth["rs"]["trigger_latency_us"]) < 5.0, t
        assert abs(t.gs_latency_us - truth["gs"]["trigger_latency_us"]) < 5.0, t
    finally:
        run_rig("session", "stop", "--socket", str(socket_path), timeout=10)
        daemon.terminate()
        try:
            daemon.wait(timeout=30)
        except subprocess.TimeoutExpired:
            daemon.kill()
            daemon.wait()
