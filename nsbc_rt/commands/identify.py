"""The ``nsbc-rt identify`` subcommand: its options and its body (outside the loop)."""

from __future__ import annotations

import argparse
import json
import sys


def _band(text: str) -> tuple[float, float]:
    try:
        low, high = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--band must be F1,F2 in Hz, not {text!r}") from None
    return low, high


def _orders(text: str) -> tuple[int, int]:
    try:
        num, den = (int(v) for v in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--orders must be NUM/DEN, e.g. 2/4, not {text!r}"
                                         ) from None
    return num, den


def add_parser(sub, default_config: str) -> argparse.ArgumentParser:
    """Add ``identify`` to the subparsers ``sub`` of ``nsbc-rt``."""
    ident = sub.add_parser(
        "identify", help="identify the table: random drive open loop, FRF, model fits",
        description="Play a band-limited random drive open loop (in process on the "
        "configured driver, or --daemon through the running daemon), estimate the FRF of "
        "table displacement over drive (H1, Welch, coherence), fit the physical "
        "parameters of eq 20-21 and a rational G0d (Sanathanan-Koerner), and write "
        "frf.npz, model.toml, frf.png and identify.json.")
    ident.add_argument("--config", default=default_config, help="TOML config file")
    ident.add_argument("--amplitude-mm", type=float, default=10.0,
                       help="peak drive [mm] (default 10)")
    ident.add_argument("--duration", type=float, default=300.0, metavar="S",
                       help="length of the random drive [s] (default 300)")
    ident.add_argument("--band", type=_band, default=(0.1, 50.0), metavar="F1,F2",
                       help="excitation and fit band [Hz] (default 0.1,50)")
    ident.add_argument("--seed", type=int, default=0, help="seed of the drive (default 0)")
    ident.add_argument("--segment", type=float, default=60.0, metavar="S",
                       help="Welch segment length [s] (default 60)")
    ident.add_argument("--orders", type=_orders, default=(2, 4), metavar="NUM/DEN",
                       help="orders of the rational fit (default 2/4, as eq 28)")
    ident.add_argument("--fit-delay", action="store_true",
                       help="also fit the delay tau in the physical fit")
    ident.add_argument("--model", help="config model whose acceleration the open-loop run "
                                       "logs (default: the first)")
    ident.add_argument("--name", default="identified",
                       help="name of the [models.NAME] written to model.toml")
    ident.add_argument("--out", default="identify-out", metavar="DIR",
                       help="output folder (default identify-out)")
    ident.add_argument("--write-model", metavar="FILE",
                       help="also write the [models.NAME] TOML snippet (model.toml) to FILE, "
                            "e.g. to append to a config")
    ident.add_argument("--daemon", action="store_true",
                       help="play it through the running daemon (real time) instead of in "
                            "process")
    ident.add_argument("--wait", type=float, default=0.0, metavar="S",
                       help="wait up to S seconds for the daemon to come up")
    ident.add_argument("--kernel", choices=("numba", "python"), default="numba",
                       help="compiled kernels or the plain-Python references (in process)")
    ident.add_argument("--json", action="store_true", help="print the summary as JSON")
    ident.add_argument("--quiet", action="store_true", help="no progress bar")
    ident.set_defaults(func=run)
    return ident


def run(args: argparse.Namespace) -> int:
    """Body of ``nsbc-rt identify``."""
    from nsbc_rt.config import load_config
    from nsbc_rt.sysid.identify import IdentifyOptions, identify, write_outputs

    config = load_config(args.config)
    options = IdentifyOptions(
        amplitude_mm=args.amplitude_mm, duration_s=args.duration, band_hz=args.band,
        seed=args.seed, segment_s=args.segment, num_order=args.orders[0],
        den_order=args.orders[1], fit_delay=args.fit_delay, model=args.model, name=args.name)
    progress = None
    bar = None
    if args.daemon and not args.quiet:
        from tqdm import tqdm

        bar = tqdm(unit="sample", file=sys.stderr, desc="identify",
                   mininterval=0.2 if sys.stderr.isatty() else 5.0)

        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)
    acquire = None
    if args.daemon:
        from functools import partial

        from nsbc_rt.service.identification import acquire_through_daemon

        acquire = partial(acquire_through_daemon, wait_s=args.wait, progress=progress)
    try:
        result = identify(config, options, acquire=acquire, kernel=args.kernel)
    finally:
        if bar is not None:
            bar.close()
    files = write_outputs(result, args.out)
    if args.write_model:
        from pathlib import Path

        target = Path(args.write_model)
        target.write_text(Path(files["model"]).read_text())
        result.files["model_copy"] = str(target)
    summary = result.summary()
    if args.json:
        print(json.dumps(summary))
        return 0
    names = [n for n in ("c0", "k0", "c2", "k2") if n in summary]
    print(f"G0d num = {summary['num']}")
    print(f"G0d den = {summary['den']}")
    print(f"  rational fit: fit_error {summary['rational_fit']['fit_error']:.4g}, "
          f"weighted_residual {summary['rational_fit']['weighted_residual']:.4g}")
    print("physical: " + ", ".join(f"{n} = {summary[n]:.6g}" for n in names))
    print(f"  physical fit: fit_error {summary['physical_fit']['fit_error']:.4g}, "
          f"weighted_residual {summary['physical_fit']['weighted_residual']:.4g}")
    coh = summary["coherence"]
    print(f"coherence: min {coh['min']:.3f}, median {coh['median']:.4f}")
    stick = summary["stick"]
    print(f"stick: required mu {stick['required_mu_peak']:.3f} vs mu_max "
          f"{stick['mu_static']:.3f} (margin {stick['margin']:.2f}x)")
    print("files: " + ", ".join(summary["files"].values()))
    return 0
