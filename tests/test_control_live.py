"""The control socket of a live daemon on the simulated rig: parallel clients, requests the
CLI would not send, a second daemon, and arbitrary bytes (a property).

One daemon serves the whole module (starting one is the expensive part).
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rig.daemon.control import ControlError, request
from rig.testing.cli import RIG, rig_env, run_rig
from rig.testing.sim_rig import SimRig, start_sim_rig
from tests.support import send_and_read

# Commands whose success is cheap and leaves nothing behind; the others are covered
# against the command table (tests/test_properties_control.py).
CHEAP_COMMANDS = (
    "ping",
    "status",
    "sessions",
    "session_stop",
    "calibration_status",
    "preview_status",
    "preview_stop",
)


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SimRig]:
    with start_sim_rig(tmp_path_factory.mktemp("control_live")) as running:
        yield running


@pytest.fixture(scope="module")
def places_before(rig: SimRig) -> dict[Path, list[str]]:
    """What the daemon's working directory and its own directory held at its start."""
    return {place: sorted(os.listdir(place)) for place in (Path.cwd(), rig.data_root.parent)}


def _raw(rig: SimRig, **message: object) -> str:
    """The daemon's error for ``message`` sent as is (no CLI checks); fails if it was taken."""
    with pytest.raises(ControlError) as refused:
        request(rig.socket_path, **message)
    return str(refused.value)


def _no_sessions(rig: SimRig) -> bool:
    return not rig.data_root.exists() or not any(rig.data_root.iterdir())


# -- 5 ---------------------------------------------------------------------------------


def test_fifty_concurrent_rig_status_all_succeed(rig: SimRig) -> None:
    command = [*RIG, "status", "--json", "--socket", str(rig.socket_path)]
    clients = [
        subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=rig_env())
        for _ in range(50)
    ]
    results = [(client.wait(timeout=120), *client.communicate()) for client in clients]
    failed = [err.decode() for code, _, err in results if code != 0]
    assert not failed, f"{len(failed)} of 50 failed: {failed[0]}"
    assert all(json.loads(out)["backend"] == "sim" for _, out, _ in results)


# -- 8 ---------------------------------------------------------------------------------


def test_requests_the_cli_would_refuse_are_refused_by_the_daemon(rig: SimRig) -> None:
    assert "pairs must be at least 1, got -3" in _raw(
        rig, command="session_start", scene="t2", pairs=-3
    )
    endless = _raw(rig, command="session_start", scene="t2")
    assert "a session needs an end" in endless
    cli = rig.rig("session", "start", "--scene", "t2")
    assert cli.returncode != 0 and endless in cli.stderr  # the same message from the CLI
    assert "at least one fraction" in _raw(
        rig, command="session_start", scene="t2", pairs=5, anchors=[]
    )
    assert "duration_s = nan is not a finite number" in _raw(
        rig, command="session_start", scene="t2", duration_s=float("nan")
    )
    assert "views must be at least 3, got -1" in _raw(rig, command="capture_views", views=-1)
    assert "absolute path to a .rrd file" in _raw(
        rig, command="preview_start", save_path="relative.rrd"
    )
    assert _no_sessions(rig)
    assert request(rig.socket_path, "status")["session"] is None


def test_a_second_daemon_on_a_live_socket_is_refused(rig: SimRig) -> None:
    started = time.monotonic()
    second = run_rig(
        "daemon", *rig.config_options, "--socket", str(rig.socket_path), timeout=60
    )  # fmt: skip
    assert second.returncode == 1, second.stdout + second.stderr
    assert "Traceback" not in second.stderr
    assert f"a rig daemon is already running at {rig.socket_path}" in second.stderr
    assert time.monotonic() - started < 20  # refused before opening the devices
    assert request(rig.socket_path, "ping")["ok"]


# -- the property ------------------------------------------------------------------------

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner),
    max_leaves=8,
)
field_names = st.sampled_from(
    ["preview_id", "scene", "pairs", "duration_s", "anchors", "views", "save_path", "x"]
)
requests_ = st.fixed_dictionaries(
    {"command": st.sampled_from(CHEAP_COMMANDS) | st.text(max_size=12)},
    optional={"args": st.dictionaries(field_names | st.text(max_size=8), json_values)},
).map(lambda r: json.dumps({**r.get("args", {}), "command": r["command"]}).encode())
messages = st.one_of(
    st.binary(max_size=120),
    json_values.map(lambda v: json.dumps(v).encode()),
    requests_,
    requests_.map(lambda m: m[: len(m) // 2]),  # cut short
)


@settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(data=messages, newline=st.booleans())
def test_any_bytes_to_the_live_socket_get_a_reply(
    rig: SimRig, places_before: dict, data: bytes, newline: bool
) -> None:
    answer = send_and_read(rig.socket_path, data + (b"\n" if newline else b""))
    assert answer.endswith(b"\n") and answer.count(b"\n") == 1, answer
    reply = json.loads(answer)
    assert isinstance(reply["ok"], bool)
    if not reply["ok"]:
        assert isinstance(reply["error"], str) and reply["error"]
        assert "Traceback" not in reply["error"]
    assert rig.process.poll() is None


def test_after_the_property_the_daemon_is_well_and_wrote_nothing_else(
    rig: SimRig, places_before: dict
) -> None:
    """Runs after the property (file order): no traceback logged, nothing outside its places."""
    assert "Traceback" not in rig.log()
    assert _no_sessions(rig)
    assert {place: sorted(os.listdir(place)) for place in places_before} == places_before
    assert sorted(os.listdir(rig.socket_path.parent)) == ["rig.sock"]
    assert request(rig.socket_path, "ping")["ok"]
