"""``nsbc-rt identify``: excitation, open-loop run, FRF, fits, files (design time).

:func:`identify` runs the whole test; :func:`write_outputs` writes

* ``frf.npz``: the measured FRF (:mod:`nsbc_rt.control.frf`);
* ``model.toml``: ``[models.NAME]`` (the rational fit) and
  ``[models.NAME_physical]`` (G0d of the fitted physical parameters), both
  ``kind = "transfer_function"``, with the fitted parameters in comments and
  a commented ``[system]`` block; a config uses them through
  ``model_files = ["model.toml"]`` (see docs/IDENTIFICATION.md);
* ``frf.png``: measured vs fitted FRF, like the paper's Figure 13;
* ``identify.json``: the summary :meth:`IdentifyResult.summary` returns.

The structure must stay in its stick state (the models are stick-state
models): :func:`stick_check` predicts the friction coefficient the interface
has to supply from the measured table acceleration and the linear storey
model, and on the simulated plant the plant's own record says whether it
slipped.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.signal

from nsbc_rt.config import GRAVITY_MPS2, Config, SystemParams
from nsbc_rt.control.frf import Frf, save_frf
from nsbc_rt.sysid.acquire import Acquisition, acquire_in_process
from nsbc_rt.sysid.excitation import Excitation, ExcitationError, band_limited_random
from nsbc_rt.sysid.fit import (
    PhysicalFit,
    RationalFit,
    coherent_fit_error,
    fit_physical,
    fit_rational,
    initial_from_rational,
    parameter_names,
    sampled_frf,
    system_values,
)
from nsbc_rt.sysid.frf import estimate_frf

#: coherence above which an FRF point counts as "good" in the summary
GOOD_COHERENCE = 0.9


@dataclass(frozen=True)
class IdentifyOptions:
    """Parameters of an identification test.

    Attributes
    ----------
    amplitude_mm
        Peak drive [mm].
    duration_s
        Length of the random part [s].
    band_hz
        Excitation band and fitted band [Hz].
    seed
        Seed of the excitation noise.
    taper_s
        Half-cosine ramps at both ends [s].
    segment_s
        Welch segment length [s]: long enough for the sharpest feature (the
        storey's anti-resonance, ~0.1 Hz wide for the paper's plant; 20 s
        segments bias c2 by ~+3 %, 60 s by < 1 %; docs/IDENTIFICATION.md).
    num_order, den_order
        Orders of the rational fit (eq 28: 2/4).
    fit_delay
        Also fit the delay tau in the physical fit.
    model
        Config model whose acceleration the open-loop run logs (default: first).
    name
        Name of the models written to ``model.toml``.
    """

    amplitude_mm: float = 10.0
    duration_s: float = 300.0
    band_hz: tuple[float, float] = (0.1, 50.0)
    seed: int = 0
    taper_s: float = 2.0
    segment_s: float = 60.0
    num_order: int = 2
    den_order: int = 4
    fit_delay: bool = False
    model: str | None = None
    name: str = "identified"


@dataclass
class IdentifyResult:
    """Everything one identification produced."""

    config: Config
    options: IdentifyOptions
    excitation: Excitation
    acquisition: Acquisition
    frf: Frf
    rational: RationalFit
    physical: PhysicalFit
    stick: dict
    elapsed_s: float = 0.0
    files: dict = field(default_factory=dict)

    def responses(self) -> dict[str, np.ndarray]:
        """The fitted models sampled as the data (label -> response at frf.freq_hz)."""
        fs = self.frf.sample_rate_hz
        f = self.frf.freq_hz
        return {
            f"rational {self.options.num_order}/{self.options.den_order} (SK)":
                self.rational.response(f, fs),
            "physical (eq 20-21)": sampled_frf(self.physical.num, self.physical.den,
                                               self.physical.system.delay_s, fs, f),
        }

    def summary(self) -> dict:
        """The JSON object ``nsbc-rt identify --json`` prints."""
        coherence = self.frf.coherence
        params = self.physical.parameters
        rational_response, physical_response = self.responses().values()
        out = {
            "num": self.rational.num.tolist(),
            "den": self.rational.den.tolist(),
            "delay_s": self.rational.delay_s,
            **{name: params[name] for name in parameter_names(self.physical.system)},
            "physical_delay_s": params["delay_s"],
            "std_errors": self.physical.std_errors,
            "physical_num": self.physical.num.tolist(),
            "physical_den": self.physical.den.tolist(),
            "rational_fit": {"fit_error": self.rational.fit_error,
                             "weighted_residual": self.rational.weighted_residual,
                             "fit_error_coherent": coherent_fit_error(
                                 self.frf, rational_response, GOOD_COHERENCE),
                             "iterations": self.rational.iterations,
                             "converged": self.rational.converged,
                             "orders": [self.options.num_order, self.options.den_order]},
            "physical_fit": {"fit_error": self.physical.fit_error,
                             "weighted_residual": self.physical.weighted_residual,
                             "fit_error_coherent": coherent_fit_error(
                                 self.frf, physical_response, GOOD_COHERENCE),
                             "evaluations": self.physical.iterations,
                             "fit_delay": self.options.fit_delay},
            "coherence": {"min": float(np.min(coherence)), "mean": float(np.mean(coherence)),
                          "median": float(np.median(coherence)),
                          f"fraction_above_{GOOD_COHERENCE}":
                              float(np.mean(coherence > GOOD_COHERENCE)),
                          "points": int(coherence.size), "segments": self.frf.segments,
                          "segment_s": self.frf.segment_s},
            "masses_kg": {"m0": self.physical.system.table_mass_kg,
                          "m1": self.physical.system.sliding_mass_kg,
                          **{f"m{i + 2}": s.mass_kg
                             for i, s in enumerate(self.physical.system.storeys)}},
            "config_system": dict(zip(parameter_names(self.config.system),
                                      system_values(self.config.system), strict=True)),
            "stick": self.stick,
            "excitation": {"amplitude_mm": self.options.amplitude_mm, "amplitude_is": "peak",
                           "rms_mm": 1e3 * self.excitation.rms_m,
                           "duration_s": self.options.duration_s,
                           "band_hz": list(self.options.band_hz), "seed": self.options.seed,
                           "peak_velocity_mps": self.excitation.peak_velocity_mps,
                           "peak_accel_mps2": self.excitation.peak_accel_mps2,
                           "samples": self.excitation.n_samples},
            "source": self.acquisition.source,
            "run": self.acquisition.info,
            "elapsed_s": round(self.elapsed_s, 3),
        }
        out["files"] = dict(self.files)
        return out


# --------------------------------------------------------------------------- checks
def check_drive_limits(excitation: Excitation, config: Config) -> None:
    """Refuse an excitation beyond the supervisor's drive limits ([safety]).

    Velocity and acceleration are checked as backward differences, as a
    supervisor sees them sample by sample.

    Raises
    ------
    ExcitationError
        Naming the limit and the amplitude that would fit.
    """
    limits = config.safety
    if limits is None:
        return
    fs = excitation.sample_rate_hz
    disp = excitation.disp_m
    peaks = {"drive_stroke_m": float(np.max(np.abs(disp))),
             "drive_velocity_mps": float(np.max(np.abs(np.diff(disp)))) * fs,
             "drive_accel_mps2": float(np.max(np.abs(np.diff(disp, 2)))) * fs * fs}
    for key, peak in peaks.items():
        limit = float(getattr(limits, key))
        if peak > limit:
            fits = excitation.amplitude_m * 1e3 * limit / peak
            raise ExcitationError(
                f"the excitation's peak {key.removeprefix('drive_')} is {peak:.4g}, beyond "
                f"[safety] {key} = {limit:g}; an amplitude up to {fits:.3g} mm fits")


def storey_transmissibility(system: SystemParams) -> list[tuple[np.ndarray, np.ndarray]]:
    """``G_{i/1}(s)`` (storey i's absolute motion over the sliding mass's) for each storey.

    The recursion of eq 21 (see :func:`nsbc_rt.control.models.stick_state_g0d`),
    from the top storey down; returned bottom-up as (num, den) pairs.
    """
    ratios: list[tuple[np.ndarray, np.ndarray]] = []
    n_above, d_above, c_above, k_above = np.zeros(1), np.ones(1), 0.0, 0.0
    for storey in reversed(system.storeys):
        m, c, k = storey.mass_kg, storey.damping_Ns_per_m, storey.stiffness_N_per_m
        own = np.array([m, c_above + c, k_above + k])
        d_i = np.polysub(np.polymul(own, d_above), np.polymul([c_above, k_above], n_above))
        n_i = np.polymul([c, k], d_above)
        ratios.append((np.trim_zeros(n_i, "f"), np.trim_zeros(d_i, "f")))
        n_above, d_above, c_above, k_above = ratios[-1][0], ratios[-1][1], c, k
    ratios.reverse()
    chain, num, den = [], np.ones(1), np.ones(1)
    for n_i, d_i in ratios:
        num, den = np.polymul(num, n_i), np.polymul(den, d_i)
        chain.append((num, den))
    return chain


def stick_check(system: SystemParams, table_accel_mps2: np.ndarray, sample_rate_hz: float,
                mu_static: float, gravity_mps2: float = GRAVITY_MPS2) -> dict:
    """Friction coefficient the interface must supply to stay stuck.

    In the stick state the sliding mass moves with the table, storey i with
    ``G_{i/1}`` times that; the interface carries
    ``F = m1 a0 + sum_i m_i a_i`` and needs ``|F| <= mu_static M g``,
    M = m1 + sum m_i (eq 2-5, 22).  The storey responses are computed from
    the measured table acceleration (bilinear discretisation).

    Returns
    -------
    dict
        ``required_mu_peak`` [-], ``mu_static`` [-], ``margin`` (mu_static over
        the peak; > 1 means it stays stuck) and ``basis``.
    """
    accel = np.asarray(table_accel_mps2, dtype=float)
    force = system.sliding_mass_kg * accel
    for storey, (num, den) in zip(system.storeys, storey_transmissibility(system), strict=True):
        b, a = scipy.signal.bilinear(num, den, fs=sample_rate_hz)
        force = force + storey.mass_kg * scipy.signal.lfilter(b, a, accel)
    required = float(np.max(np.abs(force))) / (system.specimen_mass_kg * gravity_mps2)
    return {"required_mu_peak": required, "mu_static": float(mu_static),
            "margin": float(mu_static / required) if required > 0 else float("inf"),
            "basis": "measured table acceleration through the linear storey model"}


# --------------------------------------------------------------------------- the test
def analyse(config: Config, options: IdentifyOptions, excitation: Excitation,
            acquisition: Acquisition) -> IdentifyResult:
    """FRF, both fits and the stick check of a recorded run."""
    frf = estimate_frf(acquisition.drive_m, acquisition.table_disp_m,
                       acquisition.sample_rate_hz, segment_s=options.segment_s,
                       band_hz=options.band_hz, amplitude_mm=options.amplitude_mm)
    rational = fit_rational(frf, options.num_order, options.den_order,
                            delay_s=config.system.delay_s)
    start = initial_from_rational(config.system, rational.num, rational.den)
    physical = fit_physical(frf, config.system, initial=start, fit_delay=options.fit_delay)
    if options.fit_delay:  # refit the rational model with the fitted delay
        rational = fit_rational(frf, options.num_order, options.den_order,
                                delay_s=physical.parameters["delay_s"])
    friction = config.plant.friction
    stick = stick_check(physical.system, acquisition.table_accel_mps2,
                        acquisition.sample_rate_hz, friction.mu_max, friction.gravity_mps2)
    stick["initial_values"] = "rational fit" if start is not None else "config [system]"
    plant = acquisition.plant
    if plant:
        stick["sim_friction_coeff_peak"] = float(np.max(np.abs(plant["friction_coeff"])))
        stick["sim_max_sliding_disp_m"] = float(np.max(np.abs(plant["sliding_disp"])))
        stick["sim_slipped"] = bool(np.any(plant["slipping"])
                                    or stick["sim_max_sliding_disp_m"] > 1e-6)
        drift = plant.get("storey_drift")
        if drift is not None and drift.size:
            stick["sim_max_storey_drift_m"] = float(np.max(np.abs(drift)))
    return IdentifyResult(config, options, excitation, acquisition, frf, rational, physical,
                          stick)


def make_excitation(config: Config, options: IdentifyOptions) -> Excitation:
    """The excitation of ``options`` at the config's rate, checked against [safety]."""
    excitation = band_limited_random(options.amplitude_mm * 1e-3, options.duration_s,
                                     config.sample_rate_hz, band_hz=options.band_hz,
                                     seed=options.seed, taper_s=options.taper_s)
    check_drive_limits(excitation, config)
    return excitation


def identify(config: Config, options: IdentifyOptions, *,
             acquire: Callable[..., Acquisition] | None = None,
             kernel: str = "numba") -> IdentifyResult:
    """Run the identification test of ``options`` on ``config``'s table.

    Parameters
    ----------
    acquire
        ``acquire(config, excitation, model=...)`` plays the excitation and
        returns the :class:`~nsbc_rt.sysid.acquire.Acquisition`; None: in this
        process on the simulated plant (:func:`~nsbc_rt.sysid.acquire.acquire_in_process`).
        ``nsbc-rt identify --daemon`` passes
        :func:`nsbc_rt.service.identification.acquire_through_daemon`.
    kernel
        ``"numba"`` or ``"python"`` (in process only).
    """
    started = time.monotonic()
    excitation = make_excitation(config, options)
    if acquire is None:
        acquisition = acquire_in_process(config, excitation, model=options.model,
                                         kernel=kernel)
    else:
        acquisition = acquire(config, excitation, model=options.model)
    result = analyse(config, options, excitation, acquisition)
    result.elapsed_s = time.monotonic() - started
    return result


# --------------------------------------------------------------------------- files
def _floats(values: np.ndarray) -> str:
    return "[" + ", ".join(repr(float(v)) for v in values) + "]"


def model_toml(result: IdentifyResult) -> str:
    """The ``model.toml`` text (module docstring)."""
    opts, rational, physical = result.options, result.rational, result.physical
    names = parameter_names(physical.system)
    params, stds = physical.parameters, physical.std_errors
    units = {"c": "N s/m", "k": "N/m"}
    lines = [
        f"# nsbc-rt identify, {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}",
        f"# config {result.config.path}; {result.acquisition.source} run on driver "
        f"{result.acquisition.info.get('driver', result.config.driver.backend)!r}",
        f"# excitation: band-limited random {opts.band_hz[0]:g}-{opts.band_hz[1]:g} Hz, "
        f"{opts.amplitude_mm:g} mm peak ({1e3 * result.excitation.rms_m:.3g} mm rms), "
        f"{opts.duration_s:g} s, seed {opts.seed}",
        f"# FRF: H1, Welch {result.frf.segment_s:g} s segments x {result.frf.segments}; "
        f"coherence min {np.min(result.frf.coherence):.3f}, "
        f"median {np.median(result.frf.coherence):.4f}",
        "",
        f"# Sanathanan-Koerner fit {opts.num_order}/{opts.den_order}: fit_error "
        f"{rational.fit_error:.4g}, weighted_residual {rational.weighted_residual:.4g}",
        f"[models.{opts.name}]",
        'kind = "transfer_function"',
        f"num = {_floats(rational.num)}",
        f"den = {_floats(rational.den)}",
        f"delay_s = {rational.delay_s!r}",
        "",
        "# physical fit (eq 20-21), masses kept: "
        + ", ".join(f"m{i} = {m:g} kg" for i, m in enumerate(
            [physical.system.table_mass_kg, physical.system.sliding_mass_kg,
             *(s.mass_kg for s in physical.system.storeys)])),
    ]
    for name in names:
        lines.append(f"#   {name} = {params[name]:.6g} {units[name[0]]} "
                     f"(+- {stds.get(name, float('nan')):.3g})")
    lines += [
        f"#   delay_s = {params['delay_s']:.6g} s ({'fitted' if opts.fit_delay else 'kept'})",
        f"#   fit_error {physical.fit_error:.4g}, weighted_residual "
        f"{physical.weighted_residual:.4g}",
        f"[models.{opts.name}_physical]",
        'kind = "transfer_function"',
        f"num = {_floats(physical.num)}",
        f"den = {_floats(physical.den)}",
        f"delay_s = {params['delay_s']!r}",
        "",
        "# To build physical models (e.g. table_scale = 1.5, like LM1.5) on the fitted",
        "# values, put them in the config's [system] / [[system.storey]]:",
        f"#   table_damping_Ns_per_m = {params['c0']:.6g}",
        f"#   table_stiffness_N_per_m = {params['k0']:.6g}",
    ]
    for i in range(len(physical.system.storeys)):
        lines.append(f"#   storey {i + 2}: damping_Ns_per_m = {params[f'c{i + 2}']:.6g}, "
                     f"stiffness_N_per_m = {params[f'k{i + 2}']:.6g}")
    return "\n".join(lines) + "\n"


def write_outputs(result: IdentifyResult, out_dir: str | Path) -> dict[str, str]:
    """Write ``frf.npz``, ``model.toml``, ``frf.png`` and ``identify.json`` to ``out_dir``."""
    from nsbc_rt.sysid.plot import plot_frf

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {"frf": str(save_frf(result.frf, out / "frf.npz"))}
    model_path = out / "model.toml"
    model_path.write_text(model_toml(result))
    files["model"] = str(model_path)
    files["plot"] = str(plot_frf(result.frf, result.responses(), out / "frf.png"))
    files["summary"] = str(out / "identify.json")
    result.files = files
    Path(files["summary"]).write_text(json.dumps(result.summary(), indent=2) + "\n")
    return files
