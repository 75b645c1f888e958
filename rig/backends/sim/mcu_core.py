"""The firmware core behind the simulated MCU: in-process (CPython) or in the MicroPython VM.

Both engines run ``firmware_protocol/firmware/host_tools/sim_core.py`` over the
firmware's own pure modules (``device.py`` and what it imports); the simulated MCU only
adds the hardware around it. The firmware's ``ticks.py`` fixes the tick at one 125 MHz
PIO cycle; the simulated MCU loads it with its own ``tick_hz`` instead (the one line
``TICK_HZ = SYS_CLOCK_HZ`` replaced), so the rate a host reads from INFO is the
simulator's choice (docs/simulator.md, "Tick rate").

``cpython`` imports the modules in-process as a private set (they import each other by
plain name, so they are loaded with their names briefly in ``sys.modules`` and removed
again). ``micropython`` runs them in the MicroPython WebAssembly VM under node
(``make micropython-vm``), one request line per loop turn.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import json
import shutil
import subprocess
import sys
import threading
import types
from dataclasses import dataclass
from pathlib import Path

FIRMWARE_DIR = Path(__file__).resolve().parents[3] / "firmware_protocol" / "firmware" / "rp2040"
HOST_TOOLS = FIRMWARE_DIR.parent / "host_tools"
REPO_ROOT = FIRMWARE_DIR.parents[2]
VM_SERVER = HOST_TOOLS / "micropython_core.mjs"
VM_PACKAGE = REPO_ROOT / "node_modules" / "@micropython" / "micropython-webassembly-pyscript"
HARDWARE_MODULES = ("hal_rp2", "main")
TICK_RATE_LINE = "TICK_HZ = SYS_CLOCK_HZ"
ENGINES = ("cpython", "micropython")
_IMPORT_LOCK = threading.Lock()


class EngineUnavailableError(RuntimeError):
    """The MicroPython VM is not installed."""


@dataclass
class StepOutcome:
    """What one loop turn of the firmware core produced."""

    frames: list[bytes]
    outputs: list[list]  # ["start", schedule fields, start_ticks, edge counters] / ["stop"]
    applied: list[int]  # seq of every command applied
    duplicates: int
    events: list[tuple[int, bytes]]  # (event seq, frame) queued for sending
    events_lost: int  # since boot
    strobes_waiting: int  # strobe words left in the DMA rings for the next turn


def core_sources(tick_hz: int) -> dict[str, str]:
    """Source of every module the core needs, by module name; ``ticks`` at ``tick_hz``."""
    if tick_hz <= 0 or tick_hz % 1_000_000:
        raise ValueError(f"tick_hz must be a whole number of MHz, not {tick_hz}")
    sources = {
        path.stem: path.read_text()
        for path in sorted(FIRMWARE_DIR.glob("*.py"))
        if path.stem not in HARDWARE_MODULES
    }
    if TICK_RATE_LINE not in sources["ticks"]:
        raise RuntimeError(f"ticks.py no longer contains {TICK_RATE_LINE!r}")
    sources["ticks"] = sources["ticks"].replace(TICK_RATE_LINE, f"TICK_HZ = {tick_hz}")
    sources["sim_core"] = (HOST_TOOLS / "sim_core.py").read_text()
    return sources


def load_core_modules(tick_hz: int) -> dict[str, types.ModuleType]:
    """Import the core's modules as a private set (``sys.modules`` left as it was)."""
    sources = core_sources(tick_hz)
    modules: dict[str, types.ModuleType] = {}
    with _IMPORT_LOCK:
        saved = {name: sys.modules.pop(name) for name in sources if name in sys.modules}
        finder = _SourceFinder(sources)
        sys.meta_path.insert(0, finder)
        try:
            importlib.import_module("sim_core")
            modules = {name: sys.modules[name] for name in sources if name in sys.modules}
        finally:
            sys.meta_path.remove(finder)
            for name in sources:
                sys.modules.pop(name, None)
            sys.modules.update(saved)
    return modules


class _SourceFinder:
    """Finds the core's modules in a dict of sources (and nothing else)."""

    def __init__(self, sources: dict[str, str]) -> None:
        self._sources = sources

    def find_spec(self, name: str, path: object, target: object = None):
        """A spec for ``name`` if it is one of the core's modules."""
        if name not in self._sources:
            return None
        origin = str(HOST_TOOLS / "sim_core.py" if name == "sim_core" else FIRMWARE_DIR / name)
        return importlib.util.spec_from_loader(name, _SourceLoader(self._sources[name], origin))


class _SourceLoader(importlib.abc.Loader):
    def __init__(self, source: str, origin: str) -> None:
        self._source, self._origin = source, origin

    def create_module(self, spec: object) -> None:
        return None

    def exec_module(self, module: types.ModuleType) -> None:
        module.__file__ = self._origin
        exec(compile(self._source, self._origin, "exec"), module.__dict__)


class CpythonCore:
    """The firmware core imported in-process: the fast path."""

    def __init__(self, tick_hz: int, protocol_version: int) -> None:
        self.modules = load_core_modules(tick_hz)
        self._protocol_version = protocol_version
        self._core = None

    def boot(self, boot_id: int, now_ticks: int) -> None:
        """Start a new boot of the firmware (state lost)."""
        self._core = self.modules["sim_core"].SimCore(boot_id, now_ticks, self._protocol_version)

    def step(
        self,
        received: list[tuple[int, bytes]],
        strobes: list[tuple[int, int, int]],
        now_ticks: int,
        late_start_ticks: int = 0,
    ) -> StepOutcome:
        """One loop turn: receive, capture strobes, poll at ``now_ticks``, drain.

        ``late_start_ticks``: a run started in this turn starts that late (a fault).
        """
        return StepOutcome(**self._core.step(received, strobes, now_ticks, late_start_ticks))

    def close(self) -> None:
        """Nothing to release."""


class MicropythonCore:
    """The firmware core in the MicroPython WebAssembly VM (a node child process)."""

    def __init__(self, tick_hz: int, protocol_version: int) -> None:
        if shutil.which("node") is None or not VM_PACKAGE.is_dir():
            raise EngineUnavailableError(
                "the MicroPython VM is not installed: run `make micropython-vm` (needs node)"
            )
        self.modules = load_core_modules(tick_hz)  # the timing model's schedule rules
        self._protocol_version = protocol_version
        self._process = subprocess.Popen(
            ["node", str(VM_SERVER)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=REPO_ROOT,
        )
        self._send(json.dumps(core_sources(tick_hz)))
        if self._receive() != "ready":
            raise EngineUnavailableError("the MicroPython VM did not load the firmware core")

    def _send(self, line: str) -> None:
        assert self._process.stdin is not None
        self._process.stdin.write(line + "\n")
        self._process.stdin.flush()

    def _receive(self) -> str:
        assert self._process.stdout is not None
        line = self._process.stdout.readline()
        if not line:
            raise EngineUnavailableError("the MicroPython VM exited")
        return line.strip()

    def boot(self, boot_id: int, now_ticks: int) -> None:
        """Start a new boot of the firmware (state lost)."""
        request = {"kind": "boot", "boot_id": boot_id, "now_ticks": now_ticks}
        self._send(json.dumps({**request, "protocol_version": self._protocol_version}))
        self._receive()

    def step(
        self,
        received: list[tuple[int, bytes]],
        strobes: list[tuple[int, int, int]],
        now_ticks: int,
        late_start_ticks: int = 0,
    ) -> StepOutcome:
        """One loop turn in the VM: receive, capture strobes, poll, drain."""
        request = {
            "kind": "step",
            "received": [(ticks, data.hex()) for ticks, data in received],
            "strobes": strobes,
            "now_ticks": now_ticks,
            "late_start_ticks": late_start_ticks,
        }
        self._send(json.dumps(request))
        result = json.loads(self._receive())
        return StepOutcome(
            frames=[bytes.fromhex(f) for f in result["frames"]],
            outputs=result["outputs"],
            applied=result["applied"],
            duplicates=result["duplicates"],
            events=[(seq, bytes.fromhex(f)) for seq, f in result["events"]],
            events_lost=result["events_lost"],
            strobes_waiting=result["strobes_waiting"],
        )

    def close(self) -> None:
        """Stop the node process."""
        if self._process.stdin is not None:
            self._process.stdin.close()
        try:
            self._process.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()


def make_core(engine: str, tick_hz: int, protocol_version: int) -> CpythonCore | MicropythonCore:
    """The firmware core for ``engine`` (one of ENGINES)."""
    if engine == "cpython":
        return CpythonCore(tick_hz, protocol_version)
    if engine == "micropython":
        return MicropythonCore(tick_hz, protocol_version)
    raise ValueError(f"unknown engine {engine!r}; choose one of {', '.join(ENGINES)}")
