"""Parsing anchor lists as typed on the command line (capture_sessions.anchors)."""

from __future__ import annotations

import pytest

from capture_sessions.anchors import parse_anchor_fractions


def test_fractions_in_order_with_blanks_skipped() -> None:
    assert parse_anchor_fractions("0, 0.25 ,0.5,") == (0.0, 0.25, 0.5)
    assert parse_anchor_fractions("1") == (1.0,)


def test_a_bad_item_names_the_text_and_the_expected_form() -> None:
    with pytest.raises(ValueError, match=r"--anchors '0,x': expected numbers like 0,0.25,0.5"):
        parse_anchor_fractions("0,x", what="--anchors")


@pytest.mark.parametrize("text", ["", " , ,"])
def test_no_fraction_is_an_error(text: str) -> None:
    with pytest.raises(ValueError, match="anchor fractions needs at least one fraction"):
        parse_anchor_fractions(text)
