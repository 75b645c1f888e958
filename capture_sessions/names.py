"""Validation of the names a session puts on disk: scene names, session ids, tag keys/values.

Scene names and session ids become directory names, so they are restricted to a small
portable character set. Tag values are free text but must not smuggle in paths or control
characters either (they end up in session.json, file metadata and log lines).
"""

from __future__ import annotations

import re
import unicodedata
from collections.abc import Mapping

MAX_NAME_CHARS = 64
MAX_TAG_VALUE_CHARS = 256
MAX_SHOWN_CHARS = 80  # a value quoted in a message is cut to about this many characters
_NAME_CHARS = re.compile(r"[A-Za-z0-9._-]+")
NAME_RULE = (
    f"1-{MAX_NAME_CHARS} characters from A-Z a-z 0-9 . _ -, not starting with a dot, without '..'"
)
TAG_VALUE_RULE = (
    f"1-{MAX_TAG_VALUE_CHARS} printable characters, no '/' or '\\', not starting with a dot, "
    "without '..'"
)


class BadNameError(ValueError):
    """A name or tag was refused; the message names the value, the problem and the rule."""

    def __init__(self, what: str, value: object, problem: str, rule: str) -> None:
        self.what = what
        self.value = value
        self.problem = problem
        super().__init__(f"bad {what} {shown(value)}: {problem}; allowed: {rule}")


def first_control_char(value: str) -> str | None:
    """The first control/format character in ``value`` (C0, C1, DEL, zero-width...), if any."""
    for char in value:
        if unicodedata.category(char) in ("Cc", "Cf", "Zl", "Zp"):
            return char
    return None


def shown(value: object) -> str:
    """``repr(value)`` for a one-line message: control characters escaped, long values cut."""
    text = repr(value)
    if len(text) <= MAX_SHOWN_CHARS:
        return text
    size = f" ({len(value)} characters)" if isinstance(value, str) else ""
    return f"{text[:MAX_SHOWN_CHARS]}...{size}"


def printable(text: str) -> str:
    """``text`` safe to print on a terminal: every non-printable character as an escape."""
    if text.isprintable():
        return text
    return "".join(char if char.isprintable() else repr(char)[1:-1] for char in text)


def _check_common(value: object, what: str, max_chars: int, rule: str) -> str:
    """Checks shared by names and tag values; returns ``value`` as a str."""
    if not isinstance(value, str):
        raise BadNameError(what, value, f"is a {type(value).__name__}, not a string", rule)
    if not value:
        raise BadNameError(what, value, "is empty", rule)
    if len(value) > max_chars:
        raise BadNameError(what, value, f"has {len(value)} characters (max {max_chars})", rule)
    control = first_control_char(value)
    if control is not None:
        raise BadNameError(
            what, value, f"contains the control character U+{ord(control):04X}", rule
        )
    if "/" in value or "\\" in value:
        raise BadNameError(what, value, "contains a path separator", rule)
    if ".." in value:
        raise BadNameError(what, value, "contains '..'", rule)
    if value.startswith("."):
        raise BadNameError(what, value, "starts with a dot (hidden file)", rule)
    return value


def validate_name(value: object, what: str = "scene name") -> str:
    """Return ``value`` if it is safe as one path component (scene name, session id, key)."""
    name = _check_common(value, what, MAX_NAME_CHARS, NAME_RULE)
    if not _NAME_CHARS.fullmatch(name):
        bad = sorted({c for c in name if not _NAME_CHARS.fullmatch(c)})
        raise BadNameError(what, value, f"contains {''.join(bad)!r}", NAME_RULE)
    return name


def validate_text(value: object, what: str) -> str:
    """Return ``value`` if it is acceptable as a short free-text label (tag value, id)."""
    if isinstance(value, str) and value != value.strip():
        raise BadNameError(what, value, "has leading/trailing white space", TAG_VALUE_RULE)
    return _check_common(value, what, MAX_TAG_VALUE_CHARS, TAG_VALUE_RULE)


def validate_tags(tags: Mapping[str, str] | None) -> dict[str, str]:
    """Return a plain dict copy of ``tags`` after checking every key and value."""
    if tags is None:
        return {}
    if not isinstance(tags, Mapping):
        raise BadNameError("tags", tags, "is not a mapping of str to str", "a dict of str: str")
    return {
        validate_name(key, "tag key"): validate_text(value, f"value of tag {key!r}")
        for key, value in tags.items()
    }
