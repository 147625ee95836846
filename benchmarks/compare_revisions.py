"""Benchmark two checkouts against each other in one run: controller step, closed loop, hard loop.

Each checkout is a folder with its own virtualenv (``DIR/.venv``, the project
installed in it).  For every round the three benchmarks run once for each
checkout, alternating which goes first, so that the machine's noise of a
minute falls on both alike:

* ``bench_controller_step.py --json``: the per-sample controller step (median, p99);
* ``bench_closed_loop.py --json``: an offline run's wall time and cost per sample,
  and the paper's 18-run reproduction through the CLI with 1 and 2 jobs;
* ``bench_loop.py`` at 1 kHz (no cyclictest, no consumers): the hard loop's
  per-sample compute time (p50, p99) from its ring.  By default both
  checkouts' hard loops run at the same time, each pinned to its own CPU,
  swapping CPUs from round to round (``--loop-mode concurrent``): this host's
  noise changes several-fold from one minute to the next, while the two vCPUs
  see the same noise at the same time (docs/BENCHMARKS.md (c)), so a pair
  measured side by side compares the code, not the minute.  ``alternate``
  runs them one after the other like the other benchmarks.

It reports each figure's median over the rounds for both checkouts, the ratio
of the medians candidate / baseline (below 1: the candidate is faster) and the
median of the rounds' own ratios (each round's pair measured minutes, or for
the hard loop seconds, apart).

Run (as root, for the hard loop's SCHED_FIFO and mlockall)::

    python benchmarks/compare_revisions.py --baseline ../baseline [--candidate .]
        [--rounds 3] [--loop-duration 30] [--benches controller_step,closed_loop,loop]
        [--loop-mode concurrent|alternate] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _python(tree: Path) -> Path:
    python = tree / ".venv" / "bin" / "python"
    if not python.exists():
        raise SystemExit(f"{tree}: no .venv/bin/python (python3 -m venv .venv && "
                         ".venv/bin/pip install -e . in that checkout)")
    return python


def _json_of(command: list[str], cwd: Path) -> dict:
    proc = subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=3600)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def controller_step(tree: Path) -> dict:
    out = _json_of([str(_python(tree)), "benchmarks/bench_controller_step.py", "--json"], tree)
    return {"controller_step_median_us": out["fast_median_us"],
            "controller_step_p99_us": out["fast_p99_us"]}


def closed_loop(tree: Path) -> dict:
    out = _json_of([str(_python(tree)), "benchmarks/bench_closed_loop.py", "--json"], tree)
    return {"closed_loop_run_wall_s": out["run_wall_median_s"],
            "closed_loop_us_per_sample": out["us_per_sample_median"],
            "reproduction_jobs1_wall_s": out["reproduction_18_runs_wall_s_jobs1"],
            "reproduction_jobs2_wall_s": out["reproduction_18_runs_wall_s_jobs2"]}


def _loop_command(tree: Path, duration_s: int, report: Path, cpu: int | None) -> list[str]:
    command = [str(_python(tree)), "benchmarks/bench_loop.py", "--rates", "1000",
               "--duration", str(duration_s), "--no-cyclictest", "--no-consumers",
               "--cycle-samples", "0", "--host-probe-s", "0.2", "--json", str(report)]
    return command + (["--cpu", str(cpu)] if cpu is not None else [])


def _compute_figures(report: Path) -> dict:
    results = json.loads(report.read_text())
    compute = results["by_rate"]["1000"]["rounds"][0]["loop"]["compute"]
    return {"loop_1khz_compute_p50_us": compute["p50_us"],
            "loop_1khz_compute_p99_us": compute["p99_us"]}


def hard_loop(tree: Path, duration_s: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="nsbc-compare-") as tmp:
        report = Path(tmp) / "loop.json"
        proc = subprocess.run(_loop_command(tree, duration_s, report, None), cwd=tree,
                              capture_output=True, text=True, timeout=3600)
        if proc.returncode != 0:
            raise RuntimeError(f"bench_loop.py failed in {tree}:\n{proc.stderr[-2000:]}")
        return _compute_figures(report)


def hard_loops_side_by_side(trees: dict[str, Path], duration_s: int,
                            index: int) -> dict[str, dict]:
    """Both checkouts' hard loops at once, each on its own CPU (swapped every round)."""
    cpus = sorted(os.sched_getaffinity(0))[:2]
    if len(cpus) < 2:
        raise SystemExit("--loop-mode concurrent needs two CPUs")
    if index % 2:
        cpus.reverse()
    with tempfile.TemporaryDirectory(prefix="nsbc-compare-") as tmp:
        reports = {name: Path(tmp) / f"{name}.json" for name in trees}
        procs = {name: subprocess.Popen(_loop_command(tree, duration_s, reports[name], cpu),
                                        cwd=tree, stdout=subprocess.DEVNULL,
                                        stderr=subprocess.PIPE, text=True)
                 for (name, tree), cpu in zip(trees.items(), cpus, strict=True)}
        for name, proc in procs.items():
            _, err = proc.communicate(timeout=3600)
            if proc.returncode != 0:
                raise RuntimeError(f"bench_loop.py failed in {trees[name]}:\n{err[-2000:]}")
        return {name: _compute_figures(report) for name, report in reports.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", required=True, type=Path, help="the other checkout")
    parser.add_argument("--candidate", default=REPO, type=Path, help="default: this one")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--loop-duration", type=int, default=30, help="hard-loop run [s]")
    parser.add_argument("--benches", default="controller_step,closed_loop,loop",
                        help="which benchmarks, comma-separated (default: all three)")
    parser.add_argument("--loop-mode", choices=("concurrent", "alternate"),
                        default="concurrent")
    parser.add_argument("--json", help="also write the results to this file")
    args = parser.parse_args()
    trees = {"baseline": args.baseline.resolve(), "candidate": args.candidate.resolve()}
    known = {"controller_step": controller_step, "closed_loop": closed_loop,
             "loop": lambda tree: hard_loop(tree, args.loop_duration)}
    try:
        names = [name for name in args.benches.split(",") if name]
        benches = [known[name] for name in names if not (
            name == "loop" and args.loop_mode == "concurrent")]
    except KeyError as exc:
        raise SystemExit(f"--benches: unknown benchmark {exc} (known: {', '.join(known)})"
                         ) from None
    samples: dict[str, dict[str, list[float]]] = {name: {} for name in trees}
    started = time.monotonic()
    for index in range(args.rounds):
        for bench in benches:
            order = list(trees) if index % 2 == 0 else list(reversed(trees))
            for name in order:
                for key, value in bench(trees[name]).items():
                    samples[name].setdefault(key, []).append(float(value))
        if "loop" in names and args.loop_mode == "concurrent":
            pair = hard_loops_side_by_side(trees, args.loop_duration, index)
            for name, figures in pair.items():
                for key, value in figures.items():
                    samples[name].setdefault(key, []).append(float(value))
        print(f"round {index + 1}/{args.rounds} done ({time.monotonic() - started:.0f} s)",
              file=sys.stderr)
    rows = {}
    for key in samples["baseline"]:
        base = statistics.median(samples["baseline"][key])
        cand = statistics.median(samples["candidate"][key])
        paired = [c / b for b, c in zip(samples["baseline"][key], samples["candidate"][key],
                                        strict=True) if b]
        rows[key] = {"baseline_median": base, "candidate_median": cand,
                     "ratio": cand / base if base else None,
                     "median_of_round_ratios": statistics.median(paired) if paired else None,
                     "baseline_all": samples["baseline"][key],
                     "candidate_all": samples["candidate"][key]}
    print(f"{'figure':<30} {'baseline':>10} {'candidate':>10} {'ratio':>7} {'paired':>7}")
    for key, row in rows.items():
        ratio = "" if row["ratio"] is None else f"{row['ratio']:.3f}"
        paired = ("" if row["median_of_round_ratios"] is None
                  else f"{row['median_of_round_ratios']:.3f}")
        print(f"{key:<30} {row['baseline_median']:>10.3f} {row['candidate_median']:>10.3f} "
              f"{ratio:>7} {paired:>7}")
    if args.json:
        Path(args.json).write_text(json.dumps({"trees": {k: str(v) for k, v in trees.items()},
                                               "rounds": args.rounds, "figures": rows},
                                              indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
