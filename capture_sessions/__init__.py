"""Capture sessions: plan the anchor timing, record RS/GS pairs, read and check sessions.

The public API; the modules behind it are ``timing`` (the anchor timing solver),
``format`` (the on-disk format, declared once), ``recorder`` (writing a session),
``store`` (list, open, verify, repair; ``read_recorded``: a pair's file as recorded),
``paths`` (the containment rule for every path a session names) and ``names``
(validation of on-disk names).
"""

from .format import PAIR_RECORD_FIELDS, PAIR_RECORD_KEYS, PairRecord, PairTiming, RecordField
from .names import BadNameError
from .paths import SessionFileError, UnsafePathError
from .recorder import DiskFullError, RecorderError, SessionRecorder
from .store import (
    RecordedFile,
    SessionFormatError,
    SessionInUseError,
    SessionNotFoundError,
    SessionReader,
    SessionSummary,
    VerifyReport,
    find_session,
    list_sessions,
    open_session,
    read_recorded,
    repair,
    verify,
)
from .timing import InfeasiblePlanError, SessionTiming, TimingPlan, plan_timing

__all__ = [
    "PAIR_RECORD_FIELDS",
    "PAIR_RECORD_KEYS",
    "BadNameError",
    "DiskFullError",
    "InfeasiblePlanError",
    "PairRecord",
    "PairTiming",
    "RecordField",
    "RecordedFile",
    "RecorderError",
    "SessionFileError",
    "SessionFormatError",
    "SessionInUseError",
    "SessionNotFoundError",
    "SessionReader",
    "SessionRecorder",
    "SessionSummary",
    "SessionTiming",
    "TimingPlan",
    "UnsafePathError",
    "VerifyReport",
    "find_session",
    "list_sessions",
    "open_session",
    "plan_timing",
    "read_recorded",
    "repair",
    "verify",
]
