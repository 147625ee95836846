"""Run plans: a packed controller design and its reference, checked before a kernel sees them.

The daemon writes a plan file (``.npz``) at LOAD and the hard loop reads it:
the packed design of :func:`nsbc_rt.rt.controller.pack_design` (``sos``,
``sections``, ``gains``, ``delay_samples``) and the prepared reference at the
loop rate (``reference_accel`` [m/s^2], ``reference_vel`` [m/s],
``reference_disp`` [m]).  The compiled kernels index these arrays without
bounds checks, so :func:`validate_packed` and :func:`load_plan` refuse any
shape, type or value a kernel could not step safely, naming the array.  Not
real-time.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nsbc_rt.errors import NsbcError

#: the arrays of a packed design
DESIGN_ARRAYS = ("sos", "sections", "gains", "delay_samples")
#: the arrays of a reference
REFERENCE_ARRAYS = ("reference_accel", "reference_vel", "reference_disp")
#: largest model delay a plan may ask for [samples]
MAX_DELAY_SAMPLES = 1_000_000
#: names of the four section ranges in ``sections`` (pairs of first, end)
SECTION_RANGES = ("feedforward", "model", "sigma", "error")


class PlanError(NsbcError, ValueError):
    """A plan or packed design that a kernel cannot step (the message names the array)."""

    exit_code = 2


def validate_packed(packed: dict[str, np.ndarray], source: str = "design") -> None:
    """Check a packed design: shapes, dtypes, ``a0 == 1``, section ranges, delay >= 1.

    Raises
    ------
    PlanError
        ``"<source>: <array> ..."`` for the first problem found.
    """
    def fail(name: str, message: str) -> PlanError:
        return PlanError(f"{source}: {name} {message}")

    for name in DESIGN_ARRAYS:
        if name not in packed:
            raise fail(name, "is missing")
    sos = np.asarray(packed["sos"])
    if sos.ndim != 2 or sos.shape[1] != 6 or sos.shape[0] < 2:
        raise fail("sos", f"must have shape (n >= 2, 6), not {sos.shape}")
    if not np.issubdtype(sos.dtype, np.floating) or not np.all(np.isfinite(sos)):
        raise fail("sos", "must hold finite floating-point coefficients")
    if not np.all(sos[:, 3] == 1.0):
        bad = int(np.argmax(sos[:, 3] != 1.0))
        raise fail("sos", f"section {bad} has a0 = {float(sos[bad, 3])!r}, not 1")
    sections = np.asarray(packed["sections"])
    if sections.shape != (8,) or not np.issubdtype(sections.dtype, np.integer):
        raise fail("sections", f"must be 8 integers, not {sections.dtype} {sections.shape}")
    end = 0
    n = sos.shape[0]
    for i, part in enumerate(SECTION_RANGES):
        first, stop = int(sections[2 * i]), int(sections[2 * i + 1])
        if not 0 <= first <= stop <= n:
            raise fail("sections", f"{part} range [{first}, {stop}) is outside the "
                                   f"{n} sections")
        if part in ("model", "sigma") and stop == first:
            raise fail("sections", f"{part} range is empty")
        if stop > first:
            if first < end:
                raise fail("sections", f"{part} range [{first}, {stop}) overlaps the one "
                                       "before it")
            end = stop
    gains = np.asarray(packed["gains"])
    if gains.shape != (3,) or not np.issubdtype(gains.dtype, np.floating) \
            or not np.all(np.isfinite(gains)):
        raise fail("gains", f"must be 3 finite numbers, not {gains.dtype} {gains.shape}")
    delay = np.asarray(packed["delay_samples"])
    if delay.shape != () or not np.issubdtype(delay.dtype, np.integer):
        raise fail("delay_samples", f"must be one integer, not {delay.dtype} {delay.shape}")
    if not 1 <= int(delay) <= MAX_DELAY_SAMPLES:
        raise fail("delay_samples", f"must be between 1 and {MAX_DELAY_SAMPLES}, not "
                                    f"{int(delay)}")


def validate_reference(reference: np.ndarray, source: str = "reference") -> np.ndarray:
    """Check a float64[3, n] reference (accel, vel, disp); return it C-contiguous.

    Raises
    ------
    PlanError
        If it is not 3 rows of at least 2 finite samples.
    """
    array = np.asarray(reference)
    if array.ndim != 2 or array.shape[0] != 3 or array.shape[1] < 2:
        raise PlanError(f"{source}: the reference must be 3 rows (accel, vel, disp) of at "
                        f"least 2 samples, not {array.shape}")
    if not np.issubdtype(array.dtype, np.floating) or not np.all(np.isfinite(array)):
        bad = REFERENCE_ARRAYS[int(np.argmax(~np.all(np.isfinite(array), axis=1)))] \
            if np.issubdtype(array.dtype, np.floating) else REFERENCE_ARRAYS[0]
        raise PlanError(f"{source}: {bad} must hold finite floating-point samples")
    return np.ascontiguousarray(array, dtype=np.float64)


@dataclass(frozen=True)
class Plan:
    """A checked plan: the packed design and the reference (float64[3, n])."""

    packed: dict[str, np.ndarray]
    reference: np.ndarray

    @property
    def n_samples(self) -> int:
        """Reference length [samples]."""
        return int(self.reference.shape[1])


def save_plan(path: str | Path, packed: dict[str, np.ndarray], reference_accel: np.ndarray,
              reference_vel: np.ndarray, reference_disp: np.ndarray) -> Path:
    """Write a plan file (checked first, so a bad plan is never written)."""
    reference = validate_reference(np.vstack([reference_accel, reference_vel,
                                              reference_disp]), str(path))
    validate_packed(packed, str(path))
    path = Path(path)
    with path.open("wb") as handle:
        np.savez(handle, **packed, **dict(zip(REFERENCE_ARRAYS, reference, strict=True)))
    return path


def load_plan(path: str | Path) -> Plan:
    """Read and check a plan file.

    Raises
    ------
    PlanError
        If the file cannot be read as a plan, or an array fails a check.
    """
    source = str(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [n for n in (*DESIGN_ARRAYS, *REFERENCE_ARRAYS) if n not in data.files]
            if missing:
                raise PlanError(f"{source}: {missing[0]} is missing")
            packed = {name: np.asarray(data[name]) for name in DESIGN_ARRAYS}
            rows = [np.asarray(data[name]) for name in REFERENCE_ARRAYS]
    except PlanError:
        raise
    except (OSError, ValueError, EOFError) as exc:
        raise PlanError(f"{source}: not a readable plan file: {exc}") from exc
    lengths = {r.shape for r in rows}
    if len(lengths) != 1 or len(next(iter(lengths))) != 1:
        raise PlanError(f"{source}: {', '.join(REFERENCE_ARRAYS)} must be 1-D arrays of one "
                        f"length, not {[r.shape for r in rows]}")
    validate_packed(packed, source)
    reference = validate_reference(np.vstack(rows), source)
    return Plan(packed, reference)
