"""Issue 19: every bad config or calibration file is one clear error, never a traceback.

Each error is a ConfigError (or its StoreError) whose one-line message names the file, the
key, the value and the fix; the CLI prints it and exits with status 2. A bad file in the
calibration store is listed as unreadable and does not hide the others.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from click.testing import CliRunner

from calibration.charuco import BoardSpec
from calibration.model import RigCalibration, TimingCalibration
from calibration.store import CalibrationStore
from rig.backends.sim.rig import SimRigConfig, truth_calibration
from rig.cli import main
from rig.config_file import load_rig_config
from strictdata import ConfigError

REPO = Path(__file__).resolve().parents[1]


def rig(*args: object):
    """``rig ARGS`` in-process; a traceback would be ``result.exception``, not SystemExit."""
    return CliRunner().invoke(main, [str(a) for a in args])


def assert_bad_input(result, *words: str) -> None:
    """Exit status 2 with one line on stderr naming every one of ``words``."""
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit), result.exception
    message = result.stderr.strip()
    assert message.startswith("Error: ") and "\n" not in message, message
    for word in words:
        assert word in message, (word, message)


def one_line(error: pytest.ExceptionInfo, *words: str) -> str:
    message = str(error.value)
    assert "\n" not in message, message
    for word in words:
        assert word in message, (word, message)
    return message


# -- the config ---------------------------------------------------------------------------


def write_config(directory: Path, capture: str = "fps = 30.0", extra: str = "") -> Path:
    path = directory / "rig.toml"
    path.write_text(
        f'[rig]\nbackend = "sim"\ncalibration = "store/current.json"\n\n[capture]\n{capture}\n'
        + extra
    )
    return path


def test_fps_zero_is_refused_at_load(tmp_path) -> None:
    # Before: loaded, and the daemon died in the simulated camera with ZeroDivisionError.
    path = write_config(tmp_path, "fps = 0.0")
    with pytest.raises(ConfigError) as error:
        load_rig_config(path)
    one_line(error, str(path), "capture.fps = 0.0", "between 0.1 and 1000 fps")
    assert_bad_input(rig("daemon", "--config", path), "capture.fps = 0.0", str(path))


def test_a_toml_nested_100000_deep_is_refused(tmp_path) -> None:
    # Before: RecursionError from tomllib.
    path = tmp_path / "deep.toml"
    path.write_text("a = " + "[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(ConfigError) as error:
        load_rig_config(path)
    one_line(error, str(path), "more than 32 deep")
    assert_bad_input(rig("calibrate", "list", "--config", path), "more than 32 deep")


def test_dotted_keys_nested_deep_are_refused(tmp_path) -> None:
    # Before: RecursionError copying the table for the --set overrides.
    path = tmp_path / "dotted.toml"
    path.write_text(".".join(["a"] * 5000) + " = 1\n")
    with pytest.raises(ConfigError) as error:
        load_rig_config(path, ["capture.fps=15"])
    one_line(error, str(path), "a.a.a", "more than 32 deep")


@pytest.mark.parametrize(
    ("capture", "words"),
    [
        ("fps = nan", ["capture.fps = nan is not a finite number", "between 0.1 and 1000"]),
        ("fps = inf", ["capture.fps = inf"]),
        ("pair_timeout_ms = -1", ["capture.pair_timeout_ms = -1 is out of range"]),
        ("output_size = 100000000000000000000000", ["capture.output_size", "out of range"]),
        ("anchors = [0.5, 2.0]", ["capture.anchors[1] = 2.0", "between 0 and 1"]),
        ("crop = [0, 0, 100]", ["capture.crop = [0, 0, 100] has 3 items; give 0 or 4"]),
    ],
)
def test_numbers_out_of_range_name_key_value_and_range(tmp_path, capture, words) -> None:
    with pytest.raises(ConfigError) as error:
        load_rig_config(write_config(tmp_path, capture))
    one_line(error, *words)


def test_camera_and_override_values_are_checked_too(tmp_path) -> None:
    path = write_config(tmp_path, extra="[cameras.rs]\nexposure_us = 0.0\n")
    with pytest.raises(ConfigError) as error:
        load_rig_config(path)
    one_line(error, str(path), "cameras.rs.exposure_us = 0.0", "between 1 and 1000000 us")
    with pytest.raises(ConfigError) as error:
        load_rig_config(write_config(tmp_path), ["cameras.gs.width=0"])
    one_line(error, "cameras.gs.width = 0", "between 16 and 16384 px")


@pytest.mark.parametrize(
    ("backend", "sim", "words"),
    [  # found by tests/test_input_properties.py
        ("sim", "[sim.trajectory]\nkind = []\n", ["sim.trajectory", "unknown kind []"]),
        ("oak", "[sim]\nwhen = 1979-05-27\n", ["sim.when = 1979-05-27 is a date"]),
        ("sim", "[sim.rs]\nline_time_us = 0.01\n", ["sim.rs.line_time_us = 0.01 is out of"]),
    ],
)
def test_the_simulator_table_is_checked_too(tmp_path, backend, sim, words) -> None:
    # Before: a TypeError; a date the session record could not write as JSON; a truth
    # calibration that `rig sim calibration` could not save.
    path = tmp_path / "rig.toml"
    path.write_text(f'[rig]\nbackend = "{backend}"\n{sim}')
    with pytest.raises(ConfigError) as error:
        load_rig_config(path)
    one_line(error, str(path), *words)


def test_a_config_that_is_not_utf8_is_refused(tmp_path) -> None:
    path = tmp_path / "rig.toml"
    path.write_bytes(b"[rig]\nname = '\xff\xfe'\n")
    assert_bad_input(rig("calibrate", "list", "--config", path), str(path), "not UTF-8")


# -- the calibration store ------------------------------------------------------------------


@pytest.fixture(scope="module")
def truth() -> RigCalibration:
    return truth_calibration(SimRigConfig.from_dict({}))


@pytest.fixture()
def store(tmp_path, truth) -> CalibrationStore:
    """The store of the config of :func:`write_config`, with the truth in force."""
    write_config(tmp_path)
    store = CalibrationStore(tmp_path / "store")
    store.save(truth)
    store.use(truth.calibration_id)
    return store


def write_mutated(store: CalibrationStore, name: str, change) -> Path:
    """A copy of the calibration in force as ``name``.json, ``change``d (a dict -> None)."""
    data = json.loads(store.current_link.read_text())
    data["calibration_id"] = name
    change(data)
    path = store.root / f"{name}.json"
    path.write_text(json.dumps(data))  # NaN and Infinity as Python's json writes them
    return path


def test_bad_files_in_the_store_are_listed_as_unreadable(tmp_path, store, truth) -> None:
    # Before: UnicodeDecodeError / TypeError tracebacks from `rig calibrate list` and `show`.
    (store.root / "binary.json").write_bytes(b"\xff\xfe\x00garbage")
    write_mutated(store, "typed", lambda d: d.update(created_utc=7))
    config = tmp_path / "rig.toml"
    listed = rig("calibrate", "list", "--config", config)
    assert listed.exit_code == 0, listed.output
    lines = {line.lstrip("* ").split()[0]: line for line in listed.output.splitlines()}
    assert lines[truth.calibration_id].startswith("* ")  # in force, and still listed
    assert "unreadable: " in lines["binary"] and "not UTF-8" in lines["binary"]
    assert "created_utc must be a string, got 7" in lines["typed"]
    entries = json.loads(rig("calibrate", "list", "--config", config, "--json").output)
    by_id = {e["calibration_id"]: e for e in entries["calibrations"]}
    assert by_id["typed"]["kind"] == "unreadable" and "typed.json" in by_id["typed"]["error"]
    assert by_id[truth.calibration_id]["in_force"] and by_id[truth.calibration_id]["kind"] == "rig"
    assert_bad_input(rig("calibrate", "show", "binary", "--config", config), "binary.json")
    assert_bad_input(rig("calibrate", "show", "typed", "--config", config), "created_utc")
    shown = rig("calibrate", "show", truth.calibration_id, "--config", config)
    assert shown.exit_code == 0, shown.output


@pytest.mark.timeout(20)
def test_a_fifo_in_the_store_does_not_hang_the_listing(store, truth) -> None:
    os.mkfifo(store.root / "pipe.json")  # before: read_text waited for a writer
    entries = {e.calibration_id: e for e in store.entries()}
    assert entries["pipe"].kind == "unreadable" and "is not a file" in entries["pipe"].error
    assert entries[truth.calibration_id].in_force


def test_a_non_finite_calibration_is_refused_where_it_is_loaded(tmp_path, store) -> None:
    # Before: the daemon loaded it; session start then failed with "not JSON-serialisable".
    path = write_mutated(store, "nan", lambda d: d["timing"].update(gs_latency_us=float("nan")))
    with pytest.raises(ConfigError) as error:
        RigCalibration.load(path)
    one_line(error, str(path), "timing.gs_latency_us = nan", "between -1000000 and 1000000 us")
    store.current_link.unlink()
    store.current_link.symlink_to(path.name)
    config = tmp_path / "rig.toml"
    assert_bad_input(rig("calibrate", "show", "--config", config), "timing.gs_latency_us = nan")
    assert_bad_input(
        rig("daemon", "--config", config), "could not start", str(store.current_link), "nan"
    )


@pytest.mark.parametrize(
    ("change", "words"),
    [
        # Before: "cannot convert float infinity to integer" when a schedule was planned.
        pytest.param(
            lambda d: d["timing"].update(gs_latency_us=1e308),
            ["timing.gs_latency_us = 1e+308 is out of range", "between -1000000 and 1000000"],
            id="latency-1e308",
        ),
        # Before: a misleading anchor error when the lens rows were mapped.
        pytest.param(
            lambda d: d["rs"].update(dist=[0.1]),
            ["rs.dist = [0.1] has 1 items; give 4 or 5", "k1, k2, p1, p2[, k3]"],
            id="dist-one-coefficient",
        ),
        pytest.param(
            lambda d: d["residuals"].update(rms_px=float("inf")),
            ["residuals.rms_px = inf"],
            id="residual-inf",
        ),
        pytest.param(
            lambda d: d["gs"].update(width_px=0),
            ["gs.width_px = 0", "between 16 and 16384 px"],
            id="width-0",
        ),
        pytest.param(
            lambda d: d["timing"].update(line_time_us=0),
            ["timing.line_time_us = 0"],
            id="line-time-0",
        ),
        pytest.param(
            lambda d: d.update(homography_gs_to_rs=[[1, 0, 0], [0, 1], [0, 0, 1]]),
            ["homography_gs_to_rs[1] must be a list of 3"],
            id="homography-ragged",
        ),
        pytest.param(
            lambda d: d.update(parts={"timing": {"cameras": []}}),
            ["parts.timing.cameras must be a table"],
            id="parts-cameras-list",
        ),
        pytest.param(lambda d: d.pop("timing"), ["missing key timing"], id="no-timing"),
    ],
)
def test_calibration_values_are_checked_at_load(store, change, words) -> None:
    path = write_mutated(store, "bad", change)
    with pytest.raises(ConfigError) as error:
        RigCalibration.load(path)
    one_line(error, str(path), *words)


def test_a_calibration_that_would_not_load_is_not_saved(store, truth) -> None:
    timing = TimingCalibration(40.0, 60.0, float("nan"), 400)
    bad = RigCalibration(**{**truth.__dict__, "calibration_id": "fit-nan", "timing": timing})
    with pytest.raises(ConfigError) as error:
        store.save(bad)
    one_line(error, "fit-nan not saved", "timing.gs_latency_us = nan")
    assert not (store.root / "fit-nan.json").exists()


def test_a_board_file_that_is_not_utf8_is_refused(tmp_path) -> None:
    path = tmp_path / "board.json"
    path.write_bytes(b'{"squares": "11x8", "square_mm": 20, "marker_mm": 15, "x": "\xff"}')
    with pytest.raises(ConfigError) as error:
        BoardSpec.from_file(path)
    one_line(error, str(path), "not UTF-8")
