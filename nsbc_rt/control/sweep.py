"""Linear-model design by a margin sweep, and the daemon's pre-flight check (paper Sec. 3.3).

Design time only.  The paper makes NSBC robust by scaling the table's damping and
stiffness in the linear model (Linear Model 1.5: c0 and k0 x 1.5) and judges the
choice by the Nyquist curve of eq 19.  Here that choice is a search: for each
factor s of a sweep, the model ``{m0, s c0, s k0, m1, m2, c2, k2}`` (eq 26) is
analysed by :func:`nsbc_rt.control.stability.analyse` against

* the slip-state table of eq 27 (the paper's analysis), or
* a measured frequency response of the table (best the smallest-amplitude one,
  which shows what the linear fit leaves out, such as a lightly damped mode):
  the plant is then the FRF itself, drive -> acceleration ``-(2 pi f)^2 H``
  with its delay, and the margins are computed on the FRF's frequency grid.

The recommendation is the smallest factor whose loop is stable with gain and
phase margins at or above the ``[preflight]`` minimums (a loop without a
crossing has an infinite margin).  The daemon refuses to arm NSBC with a model
below the minimum (:func:`preflight_check`).

FRF files are the ``frf.npz`` that ``nsbc-rt identify`` writes, read with
:func:`nsbc_rt.control.frf.load_frf` (the one reader of that format; layout in
:mod:`nsbc_rt.control.frf` and docs/IDENTIFICATION.md).  The sweep's figures are
drawn by the caller (:mod:`nsbc_rt.plots`, for ``stability --sweep --plots``) from
:meth:`SweepResult.highlights`.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nsbc_rt.config import Config, PhysicalModelSpec
from nsbc_rt.control.frf import Frf, FrfError, load_frf
from nsbc_rt.control.stability import StabilityResult, analyse
from nsbc_rt.errors import ModelError

#: base grid of the bare-table analysis in a sweep [Hz] (refined by ``analyse``)
SWEEP_GRID_HZ = np.geomspace(1e-3, 1e3, 4001)


# --------------------------------------------------------------------------- FRF plants
@dataclass(frozen=True, eq=False)
class MeasuredPlant:
    """A measured table FRF used as the plant of the margin analysis.

    Attributes
    ----------
    frf
        The H1 estimate of table displacement over drive [m/m] (delay included),
        as :func:`nsbc_rt.sysid.frf.estimate_frf` makes it.
    source
        File it was read from ("" if made in memory).
    """

    frf: Frf
    source: str = ""

    @property
    def label(self) -> str:
        """Plant description for reports: drive amplitude (peak) and file."""
        name = Path(self.source).name if self.source else "memory"
        return f"measured FRF ({self.frf.amplitude_mm:g} mm peak, {name})"

    def plant_g0a(self, min_coherence: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(freq [Hz], drive -> acceleration ``-(2 pi f)^2 H``) at the coherent points.

        Raises
        ------
        ModelError
            If fewer than 2 points have a coherence >= ``min_coherence``.
        """
        keep = self.frf.coherence >= min_coherence
        if np.count_nonzero(keep) < 2:
            raise ModelError(f"FRF {self.source or 'memory'}: fewer than 2 points with "
                             f"coherence >= {min_coherence}")
        freq = self.frf.freq_hz[keep]
        return freq, -(2 * np.pi * freq) ** 2 * self.frf.response[keep]


def read_plant_frf(path: str | Path) -> MeasuredPlant:
    """Read an ``frf.npz`` of ``nsbc-rt identify`` as a plant (:func:`load_frf`).

    Raises
    ------
    ModelError
        If the file is missing or not a valid ``frf.npz``, or holds non-finite
        values.
    """
    try:
        frf = load_frf(path)
    except FrfError as exc:
        raise ModelError(f"FRF {exc}") from exc
    if not (np.all(np.isfinite(frf.response)) and np.all(np.isfinite(frf.coherence))):
        raise ModelError(f"FRF {path}: non-finite values")
    if frf.freq_hz.size < 2:
        raise ModelError(f"FRF {path}: needs >= 2 frequencies")
    return MeasuredPlant(frf, str(path))


# --------------------------------------------------------------------------- margins
def margins_ok(result: StabilityResult, min_gain_margin_db: float,
               min_phase_margin_deg: float) -> bool:
    """Stable, and both margins at or above their minimums (no crossing: infinite)."""
    gm = math.inf if result.gain_margin_db is None else result.gain_margin_db
    pm = math.inf if result.phase_margin_deg is None else result.phase_margin_deg
    return bool(result.stable and gm >= min_gain_margin_db and pm >= min_phase_margin_deg)


def scaled_spec(spec: PhysicalModelSpec, factor: float) -> PhysicalModelSpec:
    """``spec`` with the table's c0 and k0 scales multiplied by ``factor`` (eq 26)."""
    return dataclasses.replace(spec, name=f"{spec.name} x{factor:g}",
                               damping_scale=spec.damping_scale * factor,
                               stiffness_scale=spec.stiffness_scale * factor)


def analyse_against(config: Config, spec, frf: MeasuredPlant | None = None,
                    min_coherence: float = 0.0) -> StabilityResult:
    """Nyquist analysis of eq 19 for ``spec`` against the bare table or ``frf``.

    Raises
    ------
    ModelError
        If the model cannot be inverted, or the FRF does not reach where the
        band-pass makes the open loop small (|OL| > 0.5 at its ends).
    """
    ctrl = config.controller
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            if frf is None:
                return analyse(spec, config.system, ctrl.filter_band_hz, ctrl.filter_order,
                               ctrl.error_feedback_gain, freq_hz=SWEEP_GRID_HZ)
            result = analyse(spec, None, ctrl.filter_band_hz, ctrl.filter_order,
                             ctrl.error_feedback_gain,
                             plant_frf=frf.plant_g0a(min_coherence))
            return dataclasses.replace(result, plant=frf.label)
    except ModelError:
        raise
    except ValueError as exc:
        raise ModelError(f"model {spec.name!r}: {exc}") from exc


@dataclass(frozen=True, eq=False)
class SweepPoint:
    """One factor of a sweep: the scaled model's analysis and its verdict."""

    factor: float
    damping_scale: float
    stiffness_scale: float
    result: StabilityResult
    passes: bool

    def summary(self) -> dict:
        """JSON-serialisable: factor, scales, margins, crossovers, stable, passes."""
        full = self.result.summary()
        return {"factor": self.factor, "damping_scale": self.damping_scale,
                "stiffness_scale": self.stiffness_scale,
                **{key: full[key] for key in ("gain_margin_db", "phase_margin_deg",
                                              "phase_crossover_hz", "gain_crossover_hz",
                                              "encirclements", "stable")},
                "passes": self.passes}


@dataclass(frozen=True, eq=False)
class SweepResult:
    """A sweep over table scales of one physical model."""

    model: str
    plant: str
    min_gain_margin_db: float
    min_phase_margin_deg: float
    points: tuple[SweepPoint, ...]

    @property
    def recommended(self) -> SweepPoint | None:
        """The smallest factor that passes (None if none does)."""
        passing = [p for p in self.points if p.passes]
        return min(passing, key=lambda p: p.factor) if passing else None

    def highlights(self) -> list[StabilityResult]:
        """The analyses worth a figure: the first and last factors and the recommended one,
        in factor order."""
        shown = {0, len(self.points) - 1}
        best = self.recommended
        if best is not None:
            shown.add(self.points.index(best))
        return [self.points[i].result for i in sorted(shown)]

    def summary(self) -> dict:
        """JSON-serialisable summary with every point and the recommendation."""
        best = self.recommended
        return {"model": self.model, "plant": self.plant,
                "min_gain_margin_db": self.min_gain_margin_db,
                "min_phase_margin_deg": self.min_phase_margin_deg,
                "recommended_factor": None if best is None else best.factor,
                "recommended_damping_scale": None if best is None else best.damping_scale,
                "recommended_stiffness_scale": None if best is None else best.stiffness_scale,
                "points": [p.summary() for p in self.points]}


def _physical(config: Config, model_name: str) -> PhysicalModelSpec:
    spec = config.model(model_name)
    if not isinstance(spec, PhysicalModelSpec):
        raise ModelError(f"model {model_name!r} is a transfer function: the sweep scales the "
                         "table's c0 and k0 of a physical model (kind = \"physical\")")
    return spec


def configured_frf(config: Config) -> MeasuredPlant | None:
    """The ``[preflight]`` FRF (None for the bare table)."""
    pre = config.preflight
    if pre.plant != "frf":
        return None
    return read_plant_frf(pre.frf_path(config.path))


def sweep(config: Config, model_name: str, factors: Sequence[float] | None = None,
          frf: MeasuredPlant | None = None, *, use_configured_plant: bool = True,
          min_gain_margin_db: float | None = None,
          min_phase_margin_deg: float | None = None) -> SweepResult:
    """Analyse ``model_name`` with its table c0, k0 scaled by each factor.

    Parameters
    ----------
    config
        Config with the model, controller and ``[preflight]`` defaults.
    model_name
        A physical model of ``config``.
    factors
        Factors on the model's c0 and k0 scales [-]; default ``[preflight]
        sweep_scales``.
    frf
        Plant FRF; default the ``[preflight]`` plant when ``use_configured_plant``
        (else the bare table of eq 27).
    min_gain_margin_db, min_phase_margin_deg
        Override the ``[preflight]`` minimums.

    Raises
    ------
    ModelError
        For a transfer-function model, an unreadable FRF or a failed analysis.
    """
    pre = config.preflight
    spec = _physical(config, model_name)
    if frf is None and use_configured_plant:
        frf = configured_frf(config)
    min_gm = pre.min_gain_margin_db if min_gain_margin_db is None else min_gain_margin_db
    min_pm = pre.min_phase_margin_deg if min_phase_margin_deg is None else min_phase_margin_deg
    points = []
    for factor in (pre.scales() if factors is None else factors):
        scaled = scaled_spec(spec, float(factor))
        result = analyse_against(config, scaled, frf, pre.min_coherence)
        points.append(SweepPoint(float(factor), scaled.damping_scale, scaled.stiffness_scale,
                                 result, margins_ok(result, min_gm, min_pm)))
    plant = points[0].result.plant if points else ("bare table (eq 27)" if frf is None
                                                   else frf.label)
    return SweepResult(model_name, plant, float(min_gm), float(min_pm), tuple(points))


# --------------------------------------------------------------------------- pre-flight
@dataclass(frozen=True)
class PreflightVerdict:
    """Outcome of the arm-time check: ``ok`` and a one-line ``message``."""

    ok: bool
    message: str
    details: dict


def _fmt(value: float | None, unit: str) -> str:
    return "none (no crossing)" if value is None else f"{value:.2f} {unit}"


def preflight_check(config: Config, model_name: str) -> PreflightVerdict:
    """Margins of NSBC with ``model_name`` against the ``[preflight]`` plant.

    Below a minimum, the message names the margins, the minimums, the plant and
    the smallest factor of the sweep that passes (if the model is physical).

    Raises
    ------
    ModelError
        If the analysis cannot be made (unreadable FRF, non-invertible model).
    """
    pre = config.preflight
    frf = configured_frf(config)
    spec = config.model(model_name)
    result = analyse_against(config, spec, frf, pre.min_coherence)
    details = {"model": model_name, "plant": result.plant,
               "gain_margin_db": result.gain_margin_db,
               "phase_margin_deg": result.phase_margin_deg, "stable": result.stable,
               "min_gain_margin_db": pre.min_gain_margin_db,
               "min_phase_margin_deg": pre.min_phase_margin_deg}
    numbers = (f"gain margin {_fmt(result.gain_margin_db, 'dB')} (min "
               f"{pre.min_gain_margin_db:g} dB), phase margin "
               f"{_fmt(result.phase_margin_deg, 'deg')} (min {pre.min_phase_margin_deg:g} deg)"
               f"{'' if result.stable else ', closed loop UNSTABLE'} against {result.plant}")
    if margins_ok(result, pre.min_gain_margin_db, pre.min_phase_margin_deg):
        return PreflightVerdict(True, f"model {model_name!r}: {numbers}", details)
    if isinstance(spec, PhysicalModelSpec):
        best = sweep(config, model_name, frf=frf).recommended
        if best is None:
            first, last, _ = pre.sweep_scales
            advice = f"no table scale in {first:g}..{last:g} x c0, k0 reaches the minimum"
        else:
            details["suggested_factor"] = best.factor
            advice = (f"suggested: table damping/stiffness x{best.factor:g} (damping_scale = "
                      f"{best.damping_scale:g}, stiffness_scale = {best.stiffness_scale:g}: "
                      f"gain margin {_fmt(best.result.gain_margin_db, 'dB')}, phase margin "
                      f"{_fmt(best.result.phase_margin_deg, 'deg')})")
    else:
        advice = "no scale suggested for a transfer-function model"
    return PreflightVerdict(False, f"model {model_name!r} below the pre-flight margins: "
                                   f"{numbers}; {advice}", details)


# --------------------------------------------------------------------------- CLI
def run_sweep_command(config: Config, model_names: Sequence[str] | None, frf_path: str | None,
                      scales: tuple[float, float, float] | None) -> SweepResult:
    """``nsbc-rt stability --sweep``: the sweep the command line asks for.

    The model is the first of ``model_names`` or the config's first physical
    model; ``frf_path`` overrides the ``[preflight]`` plant; ``scales`` (first,
    last, step) the ``[preflight]`` factors.

    Raises
    ------
    ModelError
        If more than one model is named, the config has no physical model, the
        FRF cannot be read or a model cannot be analysed.
    """
    if model_names:
        if len(model_names) > 1:
            raise ModelError("--sweep takes one --model")
        name = model_names[0]
    else:
        physical = [n for n, s in config.models.items() if isinstance(s, PhysicalModelSpec)]
        if not physical:
            raise ModelError(f"{config.path}: no physical model to sweep")
        name = physical[0]
    frf = read_plant_frf(frf_path) if frf_path else None
    factors = None
    if scales is not None:
        factors = dataclasses.replace(config.preflight, sweep_scales=scales).scales()
    return sweep(config, name, factors, frf)


def print_sweep(summary: dict, stream) -> None:
    """The sweep as a text table and a recommendation line."""
    def fmt(value, unit):
        return "none" if value is None else f"{value:.2f} {unit}"

    print(f"{summary['model']} against {summary['plant']}: minimum gain margin "
          f"{summary['min_gain_margin_db']:g} dB, phase margin "
          f"{summary['min_phase_margin_deg']:g} deg", file=stream)
    print(f"{'factor':>7} {'gain margin':>12} {'at Hz':>7} {'phase margin':>13} {'stable':>7} "
          f"{'passes':>7}", file=stream)
    for p in summary["points"]:
        at = "" if p["phase_crossover_hz"] is None else f"{p['phase_crossover_hz']:.1f}"
        print(f"{p['factor']:>7.3g} {fmt(p['gain_margin_db'], 'dB'):>12} {at:>7} "
              f"{fmt(p['phase_margin_deg'], 'deg'):>13} {str(p['stable']).lower():>7} "
              f"{str(p['passes']).lower():>7}", file=stream)
    factor = summary["recommended_factor"]
    print("recommended: " + ("none in the range" if factor is None else
                             f"table c0, k0 x{factor:g} (damping_scale = "
                             f"{summary['recommended_damping_scale']:g}, stiffness_scale = "
                             f"{summary['recommended_stiffness_scale']:g})"), file=stream)
