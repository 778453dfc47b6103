"""`kites bench network` in its --smoke configuration (10 kites, a 2 s loss window): a real router and workers.

Only the fields and their sanity are checked, never a timing: the machine is shared.
"""

from __future__ import annotations

import json
import math

import pytest

from bench import network
from piece.cli import main

MAX_DPCM8_ERROR_M = 0.00087  # sqrt(3)/2 of the 1 mm quantum, plus float32 rounding (kite/codec.py)


def test_network_reports_latency_size_encoding_error_and_loss(tmp_path):
    out = tmp_path / "nested" / "network.json"  # the parent does not exist yet
    assert main(["bench", "network", "--smoke", "--json", str(out)]) == 0
    result = json.loads(out.read_text())

    headline = {
        "wind_latency_ms_p50",
        "wind_latency_ms_p99",
        "frame_latency_ms_p50",
        "frame_latency_ms_p99",
        "bytes_per_frame",
        "mbit_per_s_per_kite",
        "max_encoding_error_m",
        "loss_fraction_100_kites",
    }
    assert headline <= set(result)
    assert 0 < result["wind_latency_ms_p50"] <= result["wind_latency_ms_p99"]
    assert 0 < result["frame_latency_ms_p50"] <= result["frame_latency_ms_p99"]
    assert result["winds_applied"] == result["winds_sent"] == network.SMOKE.winds  # winds are reliable
    assert result["bytes_per_frame"] > 0
    assert result["mbit_per_s_per_kite"] == pytest.approx(result["bytes_per_frame"] * 8 * 60 / 1e6)
    assert 0 < result["max_encoding_error_m"] <= MAX_DPCM8_ERROR_M
    assert 0 <= result["loss_fraction_100_kites"] <= 1

    assert result["kites"] == network.SMOKE.kites and result["kites_seen"] == network.SMOKE.kites
    assert 0 < result["frames_received"] <= result["frames_expected"]
    assert result["frames_missing"] == result["frames_expected"] - result["frames_received"]
    assert 0 <= result["frames_received_of_sent"] <= result["frames_sent_by_workers"]
    [worker] = result["workers"]
    assert (worker["site"], worker["kites"]) == ("Chicago", network.SMOKE.kites)
    assert worker["statuses"] >= 2 and math.isfinite(worker["realtime_factor_min"])
    assert isinstance(result["behind"], bool)
    assert len(result["load_average_before_after"]) == 2
    assert set(result["floors"]) == {
        "mbit_per_s_per_kite_le_0_25",
        "max_encoding_error_le_1mm",
        "wind_latency_p99_le_5ms",
        "loss_lt_0_1_percent",
    }


def test_kites_are_shared_over_as_few_workers_as_fly_in_real_time():
    sites = ["Chicago", "Vancouver", "Tokyo", "Virginia"]
    assert network.shares(100, sites) == [("Chicago", 50), ("Vancouver", 50)]
    assert network.shares(10, sites) == [("Chicago", 10)]
    assert network.shares(101, sites) == [("Chicago", 34), ("Vancouver", 34), ("Tokyo", 33)]
