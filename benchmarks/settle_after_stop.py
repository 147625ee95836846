"""Where the table is when a stopped run's drive comes to rest, and when the run ends.

Kobe JMA NS at 100 % on configs/paper-sim.toml, NSBC/LM1, offline (the single
executor, unpaced), stopped at 20, 37 and 50 % of the record.  Prints one
Markdown row per stop: the table's displacement and speed (over 50 ms, as
nsbc_rt.rt.settle measures it) when the drive rests at zero, the time the
settle watch then waited, and the table at the end of the run's rows.

    .venv/bin/python benchmarks/settle_after_stop.py [RECORDS_DIR]
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

import nsbc_rt.rt.offline as offline
from nsbc_rt.config import load_config
from nsbc_rt.records import read_record
from nsbc_rt.records.prepare import prepare_reference
from nsbc_rt.rt.settle import SETTLE_WINDOW_S
from nsbc_rt.rt.states import State
from nsbc_rt.simulate import closed_loop, design_from_config

ROOT = Path(__file__).resolve().parents[1]


def stopped_run(config, reference, fraction: float):
    """The offline run of ``reference``, stopped once ``fraction`` of it has played."""

    def play(executor, controller, plan, run_info=None):
        executor.load(controller, plan)
        executor.arm()
        executor.start(run_info or {"run_id": 1})
        while executor.running:
            executor.run_once()
            if executor.state == State.RUNNING and executor.k >= fraction * plan.shape[1]:
                executor.halt("stop")

    offline.play, saved = play, offline.play
    try:
        return closed_loop(design_from_config(config, "nsbc", "LM1"), reference, config,
                           "numba", None)
    finally:
        offline.play = saved


def main() -> None:
    records = Path(sys.argv[1] if len(sys.argv) > 1 else
                   os.environ.get("NSBC_RECORDS", ROOT.parent / "shared" / "records"))
    config = load_config(ROOT / "configs" / "paper-sim.toml")
    fs = config.sample_rate_hz
    window = round(SETTLE_WINDOW_S * fs)
    reference = prepare_reference(read_record(records / "kobe1995_jma_ns.AT2"), fs, 1.0)
    print("| stopped at | table when the drive rests | settle wait | table at the run's end |")
    print("|---|---|---|---|")
    for fraction in (0.2, 0.37, 0.5):
        run = stopped_run(config, reference, fraction)
        disp, drive = run.rows["table_disp"], run.rows["drive"]
        rest = int(np.nonzero(drive != 0.0)[0][-1]) + 1

        def speed(k: int) -> float:
            return abs(float(disp[k] - disp[k - window])) * fs / window  # noqa: B023

        print(f"| {fraction:.0%} | {disp[rest] * 1e3:.1f} mm, {speed(rest) * 1e3:.1f} mm/s "
              f"| {run.run_end['settle_s']:.2f} s | {disp[-1] * 1e3:.2f} mm, "
              f"{speed(disp.size - 1) * 1e3:.2f} mm/s |")


if __name__ == "__main__":
    main()
