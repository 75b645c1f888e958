"""Properties of the control commands: any request ends in a typed request or a clear refusal.

Against the command table (every command, any JSON arguments) and against an in-process
server on a real socket (any bytes). tests/test_control_live.py sends bytes to a live
daemon too.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rig.daemon import commands as cmd
from rig.daemon.control import MALFORMED, ControlServer
from tests.support import send_and_read

PROPERTY = settings(max_examples=200, deadline=None, derandomize=True, database=None)
json_scalars = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=12)
json_values = st.recursive(
    json_scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner),
    max_leaves=10,
)
FIELDS = sorted({f.name for kind in cmd.REQUESTS.values() for f in dataclasses.fields(kind)})
commands = st.sampled_from(sorted(cmd.REQUESTS)) | st.text(max_size=12)
arguments = st.dictionaries(st.sampled_from(FIELDS) | st.text(max_size=6), json_values, max_size=6)
# Values of the types the requests take, near their bounds: accepted requests come often.
field_values = (
    st.integers(-5, 5)
    | st.floats(-1.0, 300.0)
    | st.floats()
    | st.text(max_size=8)
    | st.just("/tmp/preview.rrd")
    | st.lists(st.floats(-0.5, 1.5), max_size=3)
    | st.none()
    | st.booleans()
)


def _typed(command: str) -> st.SearchStrategy[tuple[str, dict]]:
    names = [f.name for f in dataclasses.fields(cmd.REQUESTS[command])]
    args = st.fixed_dictionaries({}, optional={name: field_values for name in names})
    return args.map(lambda a: (command, a))


typed_requests = st.sampled_from(sorted(cmd.REQUESTS)).flatmap(_typed)


def _check_request(request: object) -> None:
    """What every accepted request keeps: finite numbers, bounds, an end to a session."""
    for item in dataclasses.fields(request):
        value = getattr(request, item.name)
        if isinstance(value, float):
            assert math.isfinite(value), item.name
    if isinstance(request, cmd.SessionStart):
        assert request.pairs is not None or request.duration_s is not None
        assert request.pairs is None or request.pairs >= cmd.MIN_PAIRS
        assert request.anchors is None or len(request.anchors) > 0
    if isinstance(request, cmd.CaptureViews):
        assert request.views >= cmd.MIN_VIEWS
    if isinstance(request, cmd.PreviewStart) and request.save_path is not None:
        assert Path(request.save_path).is_absolute()


@PROPERTY
@given(command=commands, args=arguments)
def test_any_request_is_typed_or_refused_with_a_message(command: str, args: dict) -> None:
    try:
        request = cmd.parse_request(command, dict(args))
    except ValueError as error:
        message = str(error)
        assert message.startswith(("unknown command", "bad request: ")), message
        return
    assert type(request) is cmd.REQUESTS[command]
    _check_request(request)


@PROPERTY
@given(request=typed_requests)
def test_the_command_table_serves_or_refuses(request: tuple[str, dict]) -> None:
    command, args = request
    served: list[object] = []
    table = cmd.CommandTable(
        {kind: (lambda r: served.append(r) or cmd.Empty()) for kind in cmd.REQUESTS.values()}
    )
    try:
        assert table.handle(command, dict(args)) == {}
    except ValueError:
        assert not served
    else:
        assert len(served) == 1
        _check_request(served[0])


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """An in-process server of the real command table, every handler a no-op."""
    path = tmp_path_factory.mktemp("control") / "rig.sock"
    table = cmd.CommandTable({kind: (lambda r: cmd.Empty()) for kind in cmd.REQUESTS.values()})
    control = ControlServer(path, table.handle, read_timeout_s=1.0)
    thread = threading.Thread(target=control.serve_forever, kwargs={"poll_interval": 0.05})
    thread.start()
    yield path
    control.shutdown()
    thread.join()
    control.server_close()


def _exchange(path: Path, data: bytes) -> dict:
    answer = send_and_read(path, data, timeout_s=5.0)
    assert answer.endswith(b"\n") and answer.count(b"\n") == 1, answer
    return json.loads(answer)


requests = st.builds(
    lambda command, args: json.dumps({**args, "command": command}).encode(), commands, arguments
)


@settings(max_examples=150, deadline=None, derandomize=True, database=None)
@given(
    data=st.binary(max_size=200) | json_values.map(lambda v: json.dumps(v).encode()) | requests,
    newline=st.booleans(),
)
def test_any_bytes_on_the_socket_get_one_reply(server: Path, data: bytes, newline: bool) -> None:
    reply = _exchange(server, data + (b"\n" if newline else b""))
    if reply["ok"]:
        return
    error = reply["error"]
    assert isinstance(error, str)
    assert error == MALFORMED or error.startswith(("unknown command", "bad request: ")), error
