"""The end of a run waits for the table: nsbc_rt.rt.settle and its use by the executor.

References: the speed estimate is a first difference across the 50 ms window,
exact for a displacement linear in time (closed form); the run's end is judged
on the logged displacement the same way, so "the log ends with the table at
rest" is measured with the estimator's own definition.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import nsbc_rt.rt.offline as offline
from nsbc_rt.config import load_config
from nsbc_rt.config.safety import limits_from_mapping
from nsbc_rt.errors import ConfigError
from nsbc_rt.records import read_record
from nsbc_rt.records.prepare import prepare_reference
from nsbc_rt.rt.settle import SETTLE_WINDOW_S, SettleWatch
from nsbc_rt.rt.states import State
from nsbc_rt.simulate import closed_loop, design_from_config

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper-sim.toml"


def _limits(velocity=0.005, hold=0.2, timeout=10.0):
    return SimpleNamespace(settle_velocity_mps=velocity, settle_hold_s=hold,
                           settle_timeout_s=timeout)


def _end_speed(disp: np.ndarray, fs: float) -> float:
    """The table's speed over the log's last window [m/s], as SettleWatch measures it."""
    window = round(SETTLE_WINDOW_S * fs)
    return abs(float(disp[-1] - disp[-1 - window])) * fs / window


@pytest.mark.parametrize("speed", [0.0, 0.003, 0.004999, 0.02, -0.3])
def test_the_speed_of_a_uniform_motion_is_exact_and_it_settles_only_below_the_limit(speed):
    fs = 1000.0
    watch = SettleWatch(_limits(), fs)
    window, hold = watch.window, watch.hold
    assert (window, hold, watch.timeout) == (50, 200, 10_000)
    over_at = None
    for k in range(watch.timeout + 5):
        if watch.update(0.01 + speed * k / fs) and over_at is None:
            over_at = k
    assert watch.speed_mps == pytest.approx(abs(speed), rel=1e-9, abs=1e-12)
    if abs(speed) <= 0.005:
        assert over_at == window + hold - 1 and watch.settled  # the first moment it can be
    else:
        assert over_at == watch.timeout - 1 and not watch.settled


def test_a_moving_sample_restarts_the_hold_and_reset_forgets_everything():
    fs = 1000.0
    watch = SettleWatch(_limits(), fs)
    for _ in range(watch.window + watch.hold - 10):
        assert not watch.update(0.0)
    assert not watch.update(0.001)          # 1 mm in 50 ms: 20 mm/s
    assert watch.quiet == 0
    watch.reset()
    assert (watch.samples, watch.quiet) == (0, 0) and np.isnan(watch.speed_mps)


def test_settle_keys_are_validated_naming_the_key():
    assert limits_from_mapping({}, "f.toml").settle_velocity_mps == 0.005
    with pytest.raises(ConfigError, match=r"safety\.settle_hold_s.*settle_timeout_s"):
        limits_from_mapping({"settle_hold_s": 5.0, "settle_timeout_s": 5.0}, "f.toml")
    with pytest.raises(ConfigError, match=r"safety\.settle_velocity_mps"):
        limits_from_mapping({"settle_velocity_mps": 2.0}, "f.toml")
    with pytest.raises(ConfigError, match=r"safety\.settle_timeout_s"):
        limits_from_mapping({"settle_timeout_s": 0.0}, "f.toml")


def _stopped_kobe(config, monkeypatch, record_path, fraction: float):
    """Kobe JMA NS at 100 % on the sim plant, NSBC/LM1, stopped at ``fraction``."""
    record = read_record(record_path("kobe1995_jma_ns.AT2"))
    reference = prepare_reference(record, config.sample_rate_hz, 1.0)

    def play(executor, controller, plan, run_info=None):
        executor.load(controller, plan)
        executor.arm()
        executor.start(run_info or {"run_id": 1})
        stop_at = int(fraction * plan.shape[1])
        while executor.running:
            executor.run_once()
            if executor.state == State.RUNNING and executor.k >= stop_at:
                executor.halt("stop")

    monkeypatch.setattr(offline, "play", play)
    return closed_loop(design_from_config(config, "nsbc", "LM1"), reference, config,
                       "numba", None)


@pytest.mark.slow
def test_a_run_stopped_mid_motion_ends_with_the_table_at_rest(monkeypatch, record_path):
    config = load_config(PAPER)
    fs = config.sample_rate_hz
    run = _stopped_kobe(config, monkeypatch, record_path, 0.2)
    disp, drive = run.rows["table_disp"], run.rows["drive"]
    rested = int(np.nonzero(drive != 0.0)[0][-1]) + 1     # the first row of zero drive
    at_rest = _end_speed(disp[:rested + 1], fs)
    # when the drive came to rest the table still moved; the run waited for it
    assert at_rest > 0.005
    assert _end_speed(disp, fs) <= config.safety.settle_velocity_mps
    assert not np.any(drive[rested:])                     # zero drive while it settles
    end = run.run_end
    assert end["settled"] and end["final_state"] == "IDLE"
    assert end["settle_s"] == pytest.approx((disp.size - rested) / fs, abs=2 / fs)
    assert not [e for e in run.events if e["type"] == "not_settled"]


@pytest.mark.slow
def test_a_table_that_never_settles_ends_the_run_at_the_timeout_with_an_event(
        monkeypatch, record_path):
    config = load_config(PAPER)
    safety = dataclasses.replace(config.safety, settle_velocity_mps=1e-7,  # below the noise
                                 settle_hold_s=0.1, settle_timeout_s=0.5)
    config = dataclasses.replace(config, safety=safety)
    run = _stopped_kobe(config, monkeypatch, record_path, 0.2)
    drive = run.rows["drive"]
    rested = int(np.nonzero(drive != 0.0)[0][-1]) + 1
    assert abs(drive.size - rested - round(0.5 * config.sample_rate_hz)) <= 1  # the ramp's last row
    (event,) = [e for e in run.events if e["type"] == "not_settled"]
    assert not event["settled"] and event["settle_s"] == pytest.approx(0.5)
    assert run.run_end["settled"] is False and run.run_end["final_state"] == "IDLE"
