"""``rig calibrate``: intrinsics and the GS->RS homography from ChArUco images, the timing
from the LED, the IMU from a session, and the store.

Calibrations are versioned files in the store (the directory of the config's
``rig.calibration``, or ``--store DIR``); see :mod:`calibration.store` and
docs/calibration.md. Every command takes ``--json`` to print one JSON object.

On a new rig the ``--live`` commands each add their part to the calibration in force
(none, or a partial one), put the result in force and have the daemon reload it; the
first complete calibration comes from running all of them (``rig calibrate status``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import click

from rig import __version__
from rig.cli.options import (
    LIVE_OPTION,
    LIVE_TIMEOUT_OPTION,
    REPORT_OPTION,
    SET_OPTION,
    STORE_OPTION,
    BadInput,
    FullHelpGroup,
    board_options,
    call_daemon,
    config_option,
    json_option,
    load_config,
    socket_option,
    socket_path_or_default,
)
from rig.daemon import commands as cmd

LIVE_SOCKET_HELP = "Control socket of the daemon (with --live; as for rig status)."


def _live_capture(socket_path: str | None, views: int, timeout_s: float) -> dict:
    """Ask the daemon for ``views`` still views; returns the folders it wrote."""
    from rig.cli.progress import call_daemon_with_bar

    click.echo(
        f"capturing {views} still views on the rig: hold the board still for half a second "
        "in each pose, then move it to a new one...",
        err=True,
    )
    reply = call_daemon_with_bar(
        socket_path,
        "capture_views",
        description="views",
        timeout_s=timeout_s + 30.0,
        views=views,
        capture_timeout_s=timeout_s,
    )
    click.echo(f"captured {reply['views']} views into {reply['directory']}", err=True)
    return reply


def _adds_part(live: bool, in_force) -> bool:
    """True when a live command adds its part to the calibration in force (incomplete)."""
    return live and (in_force is None or bool(in_force.missing_parts()))


def _put_in_force(context: _Context, calibration, expected, socket_path: str | None) -> dict | None:
    """Put ``calibration`` in force and have the daemon load it; what it runs with now.

    None (with a note) when the daemon does not load the store's current.json.
    """
    _guard(context.store.use, calibration.calibration_id, expected)
    if context.config.calibration_path.resolve() != context.store.current_link.resolve():
        click.echo(
            f"note: {calibration.calibration_id} is in force in {context.store.root}, but the "
            f"daemon loads rig.calibration = {context.config.calibration_path}; set it to "
            f"{context.store.current_link}",
            err=True,
        )
        return None
    return call_daemon(socket_path, "reload_calibration")


def _echo_in_force(reloaded: dict) -> None:
    click.echo(f"in force (daemon reloaded): {reloaded['calibration_id']}")
    click.echo(reloaded["missing"] or "the calibration is complete: sessions can start")


class _Context:
    """The config, the store and the calibration in force, for one command."""

    def __init__(self, config_path: str | None, overrides: tuple[str, ...], store_dir: str | None):
        from calibration.store import CalibrationStore

        self.config = load_config(config_path, overrides)
        root = Path(store_dir) if store_dir else self.config.calibration_path.parent
        in_force = self.config.calibration_path if config_path or not store_dir else None
        self.store = CalibrationStore(root, in_force)

    def in_force(self):
        """The rig calibration in force, or None."""
        return _guard(self.store.in_force)


def _guard(function, *args, **kwargs):
    """Call ``function``; bad input (files, images, options) exits with status 2."""
    from calibration.charuco import CalibrationInputError
    from strictdata import ConfigError

    try:
        return function(*args, **kwargs)
    except (CalibrationInputError, ConfigError) as error:
        raise BadInput(str(error)) from None
    except FileExistsError as error:
        raise click.ClickException(str(error)) from None


def _board(board_file, board_squares, square_mm, marker_mm, dictionary, legacy_pattern):
    from calibration.charuco import BoardSpec, parse_squares

    if board_file:
        return _guard(BoardSpec.from_file, board_file)
    columns, rows = _guard(parse_squares, board_squares)
    return _guard(BoardSpec, columns, rows, square_mm, marker_mm, dictionary, legacy_pattern)


def _progress(total: int, description: str, unit: str = "view"):
    from tqdm import tqdm

    return tqdm(total=total, desc=description, unit=unit, disable=None, leave=False)


@click.group(cls=FullHelpGroup)
def calibrate() -> None:
    """Calibrate the rig from images of a still ChArUco board, and manage calibrations.

    First the intrinsics of each camera (rig calibrate intrinsics --camera rs / gs), then
    the GS->RS homography (rig calibrate homography), which combines them with the timing
    of the calibration in force into a new rig calibration; rig calibrate use ID puts it
    in force. The timing comes from the LED (rig calibrate timing --live); the optional
    IMU from a recorded session (rig calibrate imu SESSION). See docs/calibration.md.
    """


@calibrate.command("board")
@click.option(
    "--out", "out_path", type=click.Path(dir_okay=False), required=True,
    help="The file to write: board.pdf (vector PDF) or board.svg.",
)  # fmt: skip
@click.option(
    "--paper", type=click.Choice(["A4", "A3", "letter"]), default="A4", show_default=True,
    help="Paper size; the board is centred, portrait or landscape, whichever fits.",
)  # fmt: skip
@board_options
def board(out_path, paper, board_file, board_squares, square_mm, marker_mm, dictionary,
          legacy_pattern) -> None:  # fmt: skip
    """Write the ChArUco board the calibration expects, at true scale, to print.

    The board's parameters and the rig calibrate options to use with it are printed
    beneath it. Print at 100 % (no fit-to-page) and measure one square before you use it.
    """
    from calibration.board_sheet import write_board_sheet

    spec = _board(board_file, board_squares, square_mm, marker_mm, dictionary, legacy_pattern)
    path = _guard(write_board_sheet, spec, Path(out_path), paper)
    click.echo(f"wrote {path}: {spec.describe()} on {paper}")
    click.echo("print at 100 % and check that one square measures "
               f"{spec.square_mm:g} mm")  # fmt: skip


@calibrate.command("intrinsics")
@click.option("--camera", type=click.Choice(["rs", "gs"]), required=True, help="Which camera.")
@click.option(
    "--images",
    "images_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="View folder (or --live N).",
)
@LIVE_OPTION
@LIVE_TIMEOUT_OPTION
@socket_option(LIVE_SOCKET_HELP)
@board_options
@click.option(
    "--serial", default=None, help="Camera serial (default: from the calibration in force)."
)
@click.option("--sensor-mode", default=None, help="Sensor mode name (default: as in force).")
@click.option("--min-views", type=click.IntRange(3), default=8, show_default=True)
@click.option(
    "--max-blur-px", type=float, default=1.6, show_default=True, help="Edge spread limit."
)
@click.option(
    "--free-k3", is_flag=True, help="Also fit k3 (wide-angle lenses); fixed at 0 otherwise."
)
@REPORT_OPTION
@config_option()
@SET_OPTION
@STORE_OPTION
@json_option()
def intrinsics_command(
    camera, images_dir, live_views, live_timeout_s, socket_path, board_file, board_squares,
    square_mm, marker_mm, dictionary, legacy_pattern, serial, sensor_mode, min_views, max_blur_px,
    free_k3, report_dir, config_path, overrides, store_dir, as_json,
) -> None:  # fmt: skip
    """Fit one camera's pinhole + radial-tangential model from board views in a folder.

    Rejects blurred, moving-board and duplicate views, reports the per-view reprojection
    error and the board poses still missing, and stores a new intrinsics calibration.
    """
    from calibration.assemble import camera_defaults, intrinsics_record, with_intrinsics
    from calibration.image_folders import image_files, read_image
    from calibration.intrinsics import ScreeningLimits, calibrate_intrinsics
    from calibration.report import write_intrinsics_report
    from calibration.store import utc_now

    context = _Context(config_path, overrides, store_dir)
    board = _board(board_file, board_squares, square_mm, marker_mm, dictionary, legacy_pattern)
    if (images_dir is None) == (live_views is None):
        raise click.UsageError("give --images DIR or --live N (one of them)")
    in_force = context.in_force()
    if live_views is not None:
        captured = _live_capture(socket_path, live_views, live_timeout_s)
        images_dir = captured[f"{camera}_dir"]
        default_serial = captured["cameras"][camera]["serial"]
        default_mode = captured["cameras"][camera]["sensor_mode"]
    files = _guard(image_files, images_dir)
    views = [(p.name, _guard(read_image, p)) for p in files]
    height, width = views[0][1].shape
    if live_views is None:
        sensor = getattr(context.config.cameras, camera).sensor
        default_serial, default_mode = camera_defaults(in_force, camera, sensor, width, height)
    limits = ScreeningLimits(min_views=min_views, max_blur_px=max_blur_px)
    with _progress(len(views), f"detecting {camera.upper()}") as bar:
        result = _guard(
            calibrate_intrinsics,
            views,
            board,
            camera,
            limits=limits,
            fix_k3=not free_k3,
            serial=default_serial if serial is None else serial,
            sensor_mode=default_mode if sensor_mode is None else sensor_mode,
            where=str(images_dir),
            progress=bar.update,
        )
    now = utc_now()
    record = intrinsics_record(
        context.store,
        result,
        board,
        rig_name=context.config.rig.name,
        software_version=__version__,
        now=now,
    )
    path = _guard(context.store.save, record)
    reloaded = None
    if _adds_part(live_views is not None, in_force):
        rig = with_intrinsics(
            context.store,
            in_force,
            record,
            rig_name=context.config.rig.name,
            software_version=__version__,
            now=now,
        )
        _guard(context.store.save, rig)
        reloaded = _put_in_force(context, rig, in_force, socket_path)
    report = write_intrinsics_report(
        Path(report_dir) if report_dir else context.store.report_dir(record.calibration_id),
        result,
        dict(views),
        record.calibration_id,
        board.describe(),
    )
    summary = result.summary()
    if as_json:
        output = {
            "calibration_id": record.calibration_id,
            "path": str(path),
            "report": str(report),
            "intrinsics": record.as_dict()["intrinsics"],
            "in_force": reloaded,
            **summary,
        }
        click.echo(json.dumps(output))
        return
    intr = result.intrinsics
    click.echo(f"calibration: {record.calibration_id} ({path})")
    click.echo(
        f"{camera.upper()}: fx {intr.fx_px:.2f} fy {intr.fy_px:.2f} cx {intr.cx_px:.2f} "
        f"cy {intr.cy_px:.2f} px, dist " + ", ".join(f"{v:.5f}" for v in intr.dist)
    )
    click.echo(
        f"reprojection: {summary['rms_px']} px RMS, max {summary['max_px']} px, "
        f"{result.n_views} of {len(result.views)} views"
    )
    _echo_rejected((v.name, v.rejected) for v in result.views)
    for hint in result.missing_poses:
        click.echo(f"missing: {hint}")
    click.echo(f"report: {report}")
    if reloaded is not None:
        _echo_in_force(reloaded)


def _echo_rejected(items) -> None:
    for name, reason in items:
        if reason:
            click.echo(f"rejected {name}: {reason}")


@calibrate.command("homography")
@click.option(
    "--rs", "rs_dir", type=click.Path(file_okay=False), default=None, help="Folder of RS images."
)
@click.option(
    "--gs",
    "gs_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Folder of GS images, named like their RS pairs.",
)
@LIVE_OPTION
@LIVE_TIMEOUT_OPTION
@socket_option(LIVE_SOCKET_HELP)
@board_options
@click.option("--rs-intrinsics", default=None, help="RS intrinsics id (default: the newest).")
@click.option("--gs-intrinsics", default=None, help="GS intrinsics id (default: the newest).")
@click.option(
    "--ransac-px",
    type=float,
    default=1.0,
    show_default=True,
    help="RANSAC inlier threshold, undistorted RS pixels.",
)
@click.option("--min-views", type=click.IntRange(1), default=3, show_default=True)
@REPORT_OPTION
@config_option()
@SET_OPTION
@STORE_OPTION
@json_option()
def homography_command(
    rs_dir, gs_dir, live_views, live_timeout_s, socket_path, board_file, board_squares, square_mm,
    marker_mm, dictionary, legacy_pattern, rs_intrinsics, gs_intrinsics, ransac_px,
    min_views, report_dir, config_path, overrides, store_dir, as_json,
) -> None:  # fmt: skip
    """Fit the GS->RS homography from same-named RS/GS image pairs of a still board.

    The GS view is mirrored by the beam splitter and is flipped for marker detection.
    Corners are undistorted with the newest intrinsics of each camera (or --rs-intrinsics /
    --gs-intrinsics); the result, with the timing of the calibration in force, is stored
    as a new rig calibration. Views at two board distances measure the parallax left by
    the camera position.
    """
    from calibration.assemble import intrinsics_for, rig_calibration
    from calibration.homography import HomographyLimits, calibrate_homography
    from calibration.image_folders import paired_files, read_image
    from calibration.report import write_homography_report
    from calibration.store import utc_now

    context = _Context(config_path, overrides, store_dir)
    in_force = context.in_force()
    board = _board(board_file, board_squares, square_mm, marker_mm, dictionary, legacy_pattern)
    if live_views is not None:
        if rs_dir or gs_dir:
            raise click.UsageError("give --rs DIR --gs DIR or --live N, not both")
        captured = _live_capture(socket_path, live_views, live_timeout_s)
        rs_dir, gs_dir = captured["rs_dir"], captured["gs_dir"]
    elif not (rs_dir and gs_dir):
        raise click.UsageError("give --rs DIR and --gs DIR, or --live N")
    files = _guard(paired_files, rs_dir, gs_dir)
    pairs = [(name, _guard(read_image, rs), _guard(read_image, gs)) for name, rs, gs in files]
    rs_expected = in_force.rs if in_force else None
    gs_expected = in_force.gs if in_force else None
    rs_record = _guard(intrinsics_for, context.store, "rs", rs_intrinsics, rs_expected)
    gs_record = _guard(intrinsics_for, context.store, "gs", gs_intrinsics, gs_expected)
    limits = HomographyLimits(ransac_px=ransac_px, min_pairs=min_views)
    with _progress(len(pairs), "detecting pairs") as bar:
        result = _guard(
            calibrate_homography,
            pairs,
            board,
            rs_record.intrinsics if rs_record else None,
            gs_record.intrinsics if gs_record else None,
            limits=limits,
            where=f"{rs_dir} and {gs_dir}",
            progress=bar.update,
        )
    now = utc_now()
    calibration = rig_calibration(
        context.store,
        in_force,
        result,
        board,
        rs_record,
        gs_record,
        image_shape=pairs[0][1].shape,
        rig_name=context.config.rig.name,
        software_version=__version__,
        now=now,
    )
    path = _guard(context.store.save, calibration)
    reloaded = None
    if _adds_part(live_views is not None, in_force):
        reloaded = _put_in_force(context, calibration, in_force, socket_path)
    report = write_homography_report(
        Path(report_dir) if report_dir else context.store.report_dir(calibration.calibration_id),
        result,
        {name: (rs, gs) for name, rs, gs in pairs},
        calibration.calibration_id,
        board.describe(),
        (rs_record.intrinsics if rs_record else None, gs_record.intrinsics if gs_record else None),
    )
    summary = result.summary()
    if as_json:
        output = {
            "calibration_id": calibration.calibration_id,
            "path": str(path),
            "report": str(report),
            "sources": calibration.sources,
            "in_force": reloaded,
            **summary,
        }
        click.echo(json.dumps(output))
        return
    click.echo(f"calibration: {calibration.calibration_id} ({path})")
    click.echo("homography GS->RS:")
    for row in result.homography_gs_to_rs:
        click.echo("  " + "  ".join(f"{v: .6g}" for v in row))
    click.echo(
        f"residual: {summary['rms_px']} px RMS, max {summary['max_px']} px, "
        f"RANSAC inliers {100 * result.inlier_share:.1f} %, {result.n_views} of "
        f"{len(result.pairs)} pairs"
    )
    for group in result.distance_groups:
        click.echo(
            f"at {group.distance_mm / 1000:.2f} m ({group.n_views} pairs): residual "
            f"{group.rms_px:.3f} px RMS, parallax {group.parallax_px:.2f} px"
        )
    _echo_rejected((p.name, p.rejected) for p in result.pairs)
    for hint in result.hints:
        click.echo(f"note: {hint}")
    click.echo(f"report: {report}")
    if reloaded is not None:
        _echo_in_force(reloaded)
    else:
        click.echo(f"put it in force: rig calibrate use {calibration.calibration_id}")


def sweep_announcement(plan: dict) -> str:
    """The line that starts the LED sweep: its runs and frames, and how long they take."""
    twice = (
        ", a first sweep on the nominal timing (no timing in force) and one on its fit"
        if plan["nominal_first"]
        else ""
    )
    return (
        f"running the LED sweep in the daemon: {plan['runs']} schedule runs, {plan['frames']} "
        f"frames at {plan['frame_rate_hz']:g} fps{twice}; about {plan['expected_s']:.0f} s..."
    )


@calibrate.command("timing")
@click.option(
    "--live",
    is_flag=True,
    help="Run the LED sweep on the rig through the running daemon (required).",
)
@click.option(
    "--pulse-us",
    type=click.FloatRange(cmd.MIN_PULSE_US),
    default=200.0,
    show_default=True,
    help="LED pulse width; long enough to see, shorter than the exposures.",
)
@click.option(
    "--use",
    "put_in_force",
    is_flag=True,
    help="Put the new calibration in force (the daemon reloads it); the default while the "
    "calibration in force is incomplete.",
)
@socket_option("Control socket of the daemon (as for rig status).")
@config_option()
@SET_OPTION
@STORE_OPTION
@json_option()
def timing_command(
    live, pulse_us, put_in_force, socket_path, config_path, overrides, store_dir, as_json
) -> None:
    """Fit line time, RS and GS latency and the GS exposure with the MCU's LED, then verify.

    The daemon sweeps an LED pulse over the RS readout and the GS exposure window
    (docs/timing-model.md, "Timing calibration with the LED"), fits, and checks that a pulse
    fired at the GS mid-exposure of a commanded anchor lights the anchor row. The result is
    saved as a new calibration: the one the daemon runs with, with its timing replaced.
    """
    from calibration.assemble import timing_calibration, verify_error_rows
    from calibration.store import StoreError, utc_now
    from calibration.timing_report import write_timing_report

    if not live:
        raise click.UsageError(
            "timing calibration needs the rig: pass --live (the LED sweep runs in the daemon)"
        )
    from rig.cli.progress import call_daemon_with_bar

    context = _Context(config_path, overrides, store_dir)
    plan = call_daemon(socket_path, "timing_plan", pulse_us=pulse_us)
    click.echo(sweep_announcement(plan), err=True)
    started_s = time.monotonic()
    fit = call_daemon_with_bar(
        socket_path, "calibrate_timing", description="LED sweep", timeout_s=600.0,
        pulse_us=pulse_us,
    )  # fmt: skip
    click.echo(f"LED sweep done in {time.monotonic() - started_s:.0f} s", err=True)
    base_id = fit["calibration_id"]
    if not base_id:  # a new rig: nothing in force yet
        base = None
    else:
        try:
            base = context.store.load(base_id)
        except StoreError:  # the daemon's calibration is not in this store: the one in force
            base = context.in_force()
        if base is None:
            raise click.ClickException(
                f"the daemon runs calibration {base_id}, which is not in {context.store.root}; "
                "give --store with the store it came from"
            )
    calibration = timing_calibration(context.store, base, fit, utc_now())
    verify_error = verify_error_rows(fit)
    path = _guard(context.store.save, calibration)
    report = write_timing_report(
        context.store.report_dir(calibration.calibration_id), fit, calibration.calibration_id
    )
    put_in_force = put_in_force or _adds_part(True, base)
    reloaded = _put_in_force(context, calibration, base, socket_path) if put_in_force else None
    result = {
        "calibration_id": calibration.calibration_id,
        "path": str(path),
        "report": str(report),
        "in_force": put_in_force,
        "missing": reloaded["missing"] if reloaded else None,
        **{
            key: fit[key]
            for key in (
                "line_time_us",
                "line_time_uncertainty_us",
                "rs_latency_us",
                "rs_latency_uncertainty_us",
                "gs_latency_us",
                "gs_latency_uncertainty_us",
                "gs_exposure_us",
                "gs_exposure_uncertainty_us",
                "verify_anchor_row",
                "verify_measured_row",
            )
        },
        "verify_error_rows": verify_error,
        "rs_samples": len(fit["rs_samples"]),
        "gs_samples": len(fit["gs_samples"]),
    }
    if as_json:
        click.echo(json.dumps(result))
        return
    click.echo(f"line time   {fit['line_time_us']:.4f} +- {fit['line_time_uncertainty_us']:.4f} us")
    click.echo(
        f"RS latency  {fit['rs_latency_us']:.2f} +- {fit['rs_latency_uncertainty_us']:.2f} us"
    )
    click.echo(
        f"GS latency  {fit['gs_latency_us']:.2f} +- {fit['gs_latency_uncertainty_us']:.2f} us"
    )
    click.echo(f"GS exposure {fit['gs_exposure_us']:.1f} us (actually used)")
    click.echo(
        f"verify      anchor row {fit['verify_anchor_row']:.2f}, LED lit row "
        f"{fit['verify_measured_row']:.2f} ({verify_error:+.3f} rows)"
    )
    click.echo(f"saved {calibration.calibration_id}: {path}")
    click.echo(f"report: {report}")
    if reloaded is not None:
        _echo_in_force(reloaded)
    else:
        click.echo(f"put it in force: rig calibrate use {calibration.calibration_id}")


@calibrate.command("imu")
@click.argument("session_ref", metavar="SESSION")
@click.option(
    "--max-offset-us",
    type=click.FloatRange(1000.0, 1e6),
    default=50_000.0,
    show_default=True,
    help="The IMU time offsets searched: +- this.",
)
@click.option(
    "--min-rate-deg-s",
    type=click.FloatRange(0.1),
    default=10.0,
    show_default=True,
    help="The RMS angular rate the session needs about the camera's least-turned axis.",
)
@config_option()
@SET_OPTION
@STORE_OPTION
@json_option()
def imu_command(
    session_ref, max_offset_us, min_rate_deg_s, config_path, overrides, store_dir, as_json
) -> None:
    """Fit the IMU's rotation to the RS camera, its time offset and the gyro bias.

    SESSION (a directory, or an id under the config's data root) is a recorded session in
    which the rig was turned about all three axes, ideally about the camera (10-20 s, a
    textured scene a few metres away). The camera's rotation between GS frames, from the
    images, is compared with the gyroscope over the same intervals. The result is saved as
    a new calibration: the one in force with the IMU added (rig calibrate use ID puts it
    in force). See docs/calibration.md, The IMU.
    """
    from calibration.assemble import imu_calibration
    from calibration.imu import ImuLimits, calibrate_imu
    from calibration.model import RigCalibration
    from calibration.store import check_same_camera, utc_now
    from capture_sessions.imu_calibration import session_gyro, session_intervals
    from capture_sessions.store import open_session
    from rig.cli.options import session_errors

    context = _Context(config_path, overrides, store_dir)
    in_force = context.in_force()
    if in_force is None:
        raise click.ClickException(
            f"no calibration in force ({context.store.in_force_path}): the IMU is added to "
            "it; see rig calibrate status"
        )
    with session_errors():
        reader = open_session(session_ref, context.config.data_root)
    recorded_with = _guard(RigCalibration.from_data, reader.record["calibration"])
    if in_force.rs is not None and recorded_with.rs is not None:
        _guard(check_same_camera, in_force.rs, recorded_with.rs,
               f"session {reader.session_id} (RS camera)")  # fmt: skip
    gyro, imu_name = _guard(session_gyro, reader)
    with _progress(0, "matching GS frames", "interval") as bar, session_errors():
        intervals = _guard(
            session_intervals, reader, gyro, bar.update, lambda n: bar.reset(total=n)
        )
    limits = ImuLimits(min_rate_deg_s=min_rate_deg_s, max_offset_us=max_offset_us)
    fit = _guard(calibrate_imu, intervals, gyro, limits)
    calibration = imu_calibration(
        context.store, in_force, fit, imu_name=imu_name, session_id=reader.session_id,
        now=utc_now(),
    )  # fmt: skip
    path = _guard(context.store.save, calibration)
    summary = fit.summary()
    if as_json:
        click.echo(
            json.dumps(
                {
                    "calibration_id": calibration.calibration_id,
                    "path": str(path),
                    "session_id": reader.session_id,
                    "imu_name": imu_name,
                    "intervals_measured": len(intervals),
                    **summary,
                }
            )
        )
        return
    click.echo(f"calibration: {calibration.calibration_id} ({path})")
    rotation = ", ".join(f"{v:.3f}" for v in summary["rotation_deg"])
    click.echo(
        f"IMU {imu_name or '(unnamed)'} to RS camera: rotation vector [{rotation}] deg "
        f"(+- {fit.rotation_uncertainty_deg:.3f} deg)"
    )
    click.echo(
        f"time offset: {fit.time_offset_us:.1f} +- {fit.time_offset_uncertainty_us:.1f} us "
        "(the IMU's recorded times are late by this)"
    )
    bias = ", ".join(f"{v:.5f}" for v in fit.gyro_bias_rad_s)
    click.echo(f"gyro bias: [{bias}] rad/s (+- {fit.gyro_bias_uncertainty_rad_s:.5f})")
    rates = ", ".join(f"{v:.1f}" for v in fit.rate_rms_deg_s)
    click.echo(
        f"fit: {fit.intervals_used} of {len(intervals)} intervals ({fit.intervals_dropped} "
        f"poor image matches left out), {fit.residual_rms_deg:.3f} deg RMS left per interval, "
        f"angular speeds correlate {fit.speed_correlation:.4f}; turned at {rates} deg/s RMS"
    )
    click.echo(f"put it in force: rig calibrate use {calibration.calibration_id}")


@calibrate.command("status")
@socket_option("Control socket of the daemon (as for rig status).")
@config_option()
@SET_OPTION
@STORE_OPTION
@json_option()
def status_command(socket_path, config_path, overrides, store_dir, as_json) -> None:
    """What the calibration in force has and lacks, how old each part is, what is stale.

    The calibration in force is the config's (the store ``show`` and ``list`` read). A part
    is stale when it was made on another camera (serial) or in another sensor mode than
    the running daemon's cameras; without a daemon staleness is not checked. A daemon that
    runs another calibration is named.
    """
    from calibration.parts import CameraIdentity, missing_message, part_status
    from calibration.store import utc_now
    from rig.daemon.control import ControlError, request

    context = _Context(config_path, overrides, store_dir)
    calibration = context.in_force()
    calibration_id = calibration.calibration_id if calibration else ""
    try:
        daemon = request(socket_path_or_default(socket_path), "calibration_status")
    except (ControlError, OSError):
        daemon = None
    cameras = (
        {name: CameraIdentity(**identity) for name, identity in daemon["cameras"].items()}
        if daemon
        else None
    )
    daemon_runs_other = daemon is not None and (
        daemon["calibration_id"] != calibration_id
        or Path(daemon["path"]).resolve() != context.store.in_force_path.resolve()
    )
    status = {
        "store": str(context.store.root),
        "calibration_id": calibration_id,
        "path": str(context.store.in_force_path),
        "complete": not missing_message(calibration),
        "missing": missing_message(calibration),
        "parts": part_status(calibration, cameras, utc_now()),
        "cameras": daemon["cameras"] if daemon else {},
        "daemon": daemon is not None,
        "daemon_calibration": (
            {"calibration_id": daemon["calibration_id"], "path": daemon["path"]}
            if daemon_runs_other
            else None
        ),
    }
    if as_json:
        click.echo(json.dumps(status))
        return
    click.echo(f"in force: {status['calibration_id'] or 'none'} ({status['path']})")
    for part in status["parts"]:
        if not part["present"]:
            missing = "not calibrated (optional)" if part["optional"] else "missing"
            click.echo(f"  {part['title']:18s} {missing}: {part['command']}")
            continue
        age = part["age_s"]
        age_text = "age unknown" if age is None else _age_text(age)
        stale = f"  STALE: {part['stale']}; recalibrate: {part['command']}" if part["stale"] else ""
        click.echo(f"  {part['title']:18s} {part['calibration_id']}, {age_text}{stale}")
    if not status["daemon"]:
        click.echo("(no daemon running: staleness against the cameras not checked)")
    elif status["daemon_calibration"]:
        click.echo(_daemon_runs_other_note(status))
    click.echo("complete" if status["complete"] else "incomplete: sessions are refused")


def _daemon_runs_other_note(status: dict) -> str:
    """What the daemon runs instead of the config's calibration, and how to agree them."""
    other = status["daemon_calibration"]
    running = f"note: the daemon runs {other['calibration_id'] or 'no calibration'}"
    if Path(other["path"]).resolve() != Path(status["path"]).resolve():
        return (
            f"{running} from {other['path']}, another config's: give --socket of the daemon "
            "that runs this config, or restart the daemon with it"
        )
    return (
        f"{running}, loaded before {status['path']} changed: rig calibrate use "
        f"{status['calibration_id'] or 'ID'} has it reload"
    )


def _age_text(age_s: float) -> str:
    for unit, seconds in (("days", 86400.0), ("hours", 3600.0), ("minutes", 60.0)):
        if age_s >= seconds:
            return f"{age_s / seconds:.1f} {unit} old"
    return f"{age_s:.0f} s old"


@calibrate.command("show")
@click.argument("calibration_id", required=False)
@config_option()
@SET_OPTION
@STORE_OPTION
@json_option()
def show_command(calibration_id, config_path, overrides, store_dir, as_json) -> None:
    """Show a calibration (default: the one in force)."""
    context = _Context(config_path, overrides, store_dir)
    if calibration_id is None:
        calibration = context.in_force()
        if calibration is None:
            raise click.ClickException(
                f"no calibration in force ({context.store.in_force_path} does not exist); "
                "see rig calibrate list and rig calibrate use ID"
            )
    else:
        calibration = _guard(context.store.load, calibration_id)
    data = calibration.as_dict()
    if as_json:
        click.echo(json.dumps(data))
        return
    _echo_tree(data, 0)


def _echo_tree(data: Any, depth: int) -> None:
    for key, value in data.items():
        if isinstance(value, dict) and value:
            click.echo(f"{'  ' * depth}{key}:")
            _echo_tree(value, depth + 1)
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            click.echo(f"{'  ' * depth}{key}: {len(value)} entries (--json for all)")
        else:
            click.echo(f"{'  ' * depth}{key}: {value}")


@calibrate.command("list")
@config_option()
@SET_OPTION
@STORE_OPTION
@json_option()
def list_command(config_path, overrides, store_dir, as_json) -> None:
    """List the calibrations in the store, oldest first; * marks the one in force."""
    context = _Context(config_path, overrides, store_dir)
    entries = context.store.entries()
    if as_json:
        click.echo(
            json.dumps(
                {
                    "store": str(context.store.root),
                    "in_force": context.store.in_force_id(),
                    "calibrations": [e.as_dict() for e in entries],
                }
            )
        )
        return
    if not entries:
        click.echo(f"no calibrations in {context.store.root}")
        return
    for entry in entries:
        mark = "*" if entry.in_force else " "
        click.echo(f"{mark} {entry.calibration_id:36s} {entry.created_utc:29s} {entry.summary}")


@calibrate.command("use")
@click.argument("calibration_id")
@click.option(
    "--new-cameras",
    is_flag=True,
    help="Accept other camera serials than the calibration in force (cameras replaced).",
)
@socket_option("Control socket of a running daemon, which reloads the calibration.")
@config_option()
@SET_OPTION
@STORE_OPTION
@json_option()
def use_command(
    calibration_id, new_cameras, socket_path, config_path, overrides, store_dir, as_json
) -> None:
    """Put a rig calibration in force: point the store's current.json at it.

    Refused if it was made for other cameras or another sensor mode than the calibration
    in force and the config's [cameras] (pass --new-cameras after replacing a camera).
    A running daemon that loads it reloads it.
    """
    from calibration.model import RigCalibration
    from rig.daemon.control import ControlError, request

    context = _Context(config_path, overrides, store_dir)
    calibration = _guard(context.store.load, calibration_id)
    cams = context.config.cameras
    for name, intr, section in (
        ("RS", getattr(calibration, "rs", None), cams.rs),
        ("GS", getattr(calibration, "gs", None), cams.gs),
    ):
        if isinstance(calibration, RigCalibration) and (intr.width_px, intr.height_px) != (
            section.width,
            section.height,
        ):
            raise click.ClickException(
                f"{calibration_id} is for {intr.width_px}x{intr.height_px} {name} images but the "
                f"config's cameras.{name.lower()} is {section.width}x{section.height}: "
                "calibrate that sensor mode, or fix the config"
            )
    in_force = None if new_cameras else context.in_force()
    _guard(context.store.use, calibration_id, in_force)
    link = context.store.current_link
    effective = context.config.calibration_path.resolve() == link.resolve()
    reloaded = False
    if effective:
        try:
            request(socket_path_or_default(socket_path), "reload_calibration")
            reloaded = True
        except ControlError as error:
            if "no rig daemon" not in str(error):
                raise click.ClickException(str(error)) from None
    if as_json:
        click.echo(
            json.dumps(
                {
                    "calibration_id": calibration_id,
                    "current": str(link),
                    "daemon_loads_it": effective,
                    "daemon_reloaded": reloaded,
                }
            )
        )
        return
    click.echo(f"in force: {calibration_id} ({link})" + (" (daemon reloaded)" if reloaded else ""))
    if not effective:
        click.echo(
            f"note: the daemon loads rig.calibration = {context.config.calibration_path}; set it "
            f"to {link} for rig calibrate use to take effect"
        )
