"""Tables 1-3 through the executor: the same S_t and S_f as before it, to 1e-9.

Reference: tests/data/paper_tables_889a222.json, the full-precision figures of
``simulate`` on commit 889a222, whose offline loop had no supervisor.  The
executor runs the same controller and plant with the supervisor and the
ramp-down; on these healthy runs nothing trips, so every RUNNING sample, and
so S_t and S_f, must be what they were.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from nsbc_rt.config import load_config
from nsbc_rt.records import read_record
from nsbc_rt.records.prepare import prepare_reference
from nsbc_rt.simulate import simulate

REPO = Path(__file__).resolve().parents[1]
PREVIOUS = json.loads((REPO / "tests" / "data" / "paper_tables_889a222.json").read_text())


@pytest.mark.slow
def test_tables_1_to_3_are_unchanged_to_1e9(record_path):
    config = load_config(REPO / PREVIOUS["config"])
    record = read_record(record_path(PREVIOUS["record"]))
    references = {}
    for run in PREVIOUS["runs"]:
        scale = run["scale"]
        if scale not in references:
            references[scale] = prepare_reference(record, config.sample_rate_hz, scale,
                                                  config.reference)
        result = simulate(config, references[scale], run["controller"], run["model"])
        label = f"{run['controller']}/{run['model']} at {scale:.0%}"
        assert result.completed and result.faults == [], label
        assert result.S_t == pytest.approx(run["S_t"], abs=1e-9), label
        assert result.S_f == pytest.approx(run["S_f"], abs=1e-9), label
