"""Command-line quantities in tc's units (issue 16)."""

from __future__ import annotations

import pytest

from sgi.errors import ConfigError
from sgi.quantities import parse_duration, parse_link_duration, parse_rate


def test_a_link_delay_takes_tc_units_and_refuses_a_bare_number():
    assert parse_link_duration("20ms") == pytest.approx(0.020)
    assert parse_link_duration("250us") == pytest.approx(250e-6)
    assert parse_link_duration("0.1s") == pytest.approx(0.1)
    assert parse_link_duration("0") == 0.0  # nothing to misread
    for bare in ("20", "1.5", "1e3"):
        with pytest.raises(ConfigError, match="needs its unit"):
            parse_link_duration(bare)
    with pytest.raises(ConfigError, match="not a duration"):
        parse_link_duration("fast")
    assert parse_duration("20") == 20.0  # a deadline or a linger stays in seconds


def test_rates_are_bits_per_second_and_bps_bytes_as_tc_spells_them():
    assert parse_rate("64kbit") == 64e3
    assert parse_rate("2Mbit") == 2e6
    assert parse_rate("1Mbps") == 8e6  # tc: bps is bytes per second
    assert parse_rate("8000") == 8000.0  # tc: a bare rate is bits per second
