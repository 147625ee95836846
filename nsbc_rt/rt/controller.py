"""The per-sample NSBC controller (paper eq 11, 14-15).

:class:`NsbcController` holds a :class:`~nsbc_rt.control.design.ControllerDesign`
packed into a few flat arrays and steps it once per sample::

    u_r     = q_acc r_acc + q_vel r_vel + q_disp r_disp + (R/num) r_disp   # K_r r
    y_bar   = G0a_zoh  u[k - d]                                          # linear model
    sigma   = table_accel - y_bar                                        # eq 9, 14
    u_sigma = K_sigma sigma                                              # eq 15
    u_e     = K_e (r_acc - table_accel)                                  # optional
    u       = u_r + u_sigma + u_e                                        # eq 11

``step`` is the daemon's per-sample call; ``run`` replays a whole record (given
the measured table acceleration) through the same compiled kernel.  Both are
compiled with numba; ``kernel="python"`` selects the plain-Python reference the
tests compare them against.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from nsbc_rt.control.design import ControllerDesign
from nsbc_rt.rt.plan import validate_packed
from nsbc_rt.rt.sos import sos_step, sos_step_reference

# indices of the per-sample outputs
OUT_DRIVE = 0
OUT_U_R = 1
OUT_U_SIGMA = 2
OUT_U_E = 3
OUT_MODEL_ACCEL = 4
OUT_SIGMA = 5
OUT_SIZE = 6
OUTPUT_NAMES = ("drive", "u_r", "u_sigma", "u_e", "model_accel", "sigma")

# indices into the integer parameters
_FF0, _FF1, _MOD0, _MOD1, _SIG0, _SIG1, _ERR0, _ERR1 = range(8)


@njit(cache=True, nogil=True)
def nsbc_step(sos: np.ndarray, zi: np.ndarray, sections: np.ndarray, gains: np.ndarray,
              drive_history: np.ndarray, history_pos: np.ndarray, out: np.ndarray,
              r_acc: float, r_vel: float, r_disp: float, table_accel: float) -> float:
    """One controller sample (eq 11, 14-15).

    Real-time: no allocation, no I/O, no exceptions; updates the filter states
    ``zi``, the drive history and ``out`` in place.

    Parameters
    ----------
    sos, zi
        Packed second-order sections of all filters and their states.
    sections
        int64 ``[ff0, ff1, model0, model1, sigma0, sigma1, error0, error1]``:
        section ranges of the feedforward remainder, the model, K_sigma, K_e.
    gains
        ``[q_acc, q_vel, q_disp]`` of the feedforward's polynomial part.
    drive_history, history_pos
        Ring of the last ``d`` drives (the model delay) and its write index.
    out
        float64[6] receiving drive, u_r, u_sigma, u_e, model accel, sigma.
    r_acc, r_vel, r_disp
        Reference acceleration [m/s^2], velocity [m/s], displacement [m].
    table_accel
        Measured table acceleration [m/s^2].

    Returns
    -------
    float
        The drive u [m].
    """
    u_r = gains[0] * r_acc + gains[1] * r_vel + gains[2] * r_disp + sos_step(
        sos, zi, sections[_FF0], sections[_FF1], r_disp)
    pos = history_pos[0]
    model_accel = sos_step(sos, zi, sections[_MOD0], sections[_MOD1], drive_history[pos])
    sigma = table_accel - model_accel
    u_sigma = sos_step(sos, zi, sections[_SIG0], sections[_SIG1], sigma)
    u_e = 0.0
    if sections[_ERR1] > sections[_ERR0]:
        u_e = sos_step(sos, zi, sections[_ERR0], sections[_ERR1], r_acc - table_accel)
    drive = u_r + u_sigma + u_e
    drive_history[pos] = drive
    pos += 1
    if pos == drive_history.shape[0]:
        pos = 0
    history_pos[0] = pos
    out[OUT_DRIVE] = drive
    out[OUT_U_R] = u_r
    out[OUT_U_SIGMA] = u_sigma
    out[OUT_U_E] = u_e
    out[OUT_MODEL_ACCEL] = model_accel
    out[OUT_SIGMA] = sigma
    return drive


@njit(cache=True, nogil=True)
def nsbc_run(sos: np.ndarray, zi: np.ndarray, sections: np.ndarray, gains: np.ndarray,
             drive_history: np.ndarray, history_pos: np.ndarray, r_acc: np.ndarray,
             r_vel: np.ndarray, r_disp: np.ndarray, table_accel: np.ndarray,
             outputs: np.ndarray) -> None:
    """Step :func:`nsbc_step` over whole arrays; ``outputs`` has shape (n, 6)."""
    for k in range(r_acc.shape[0]):
        nsbc_step(sos, zi, sections, gains, drive_history, history_pos, outputs[k],
                  r_acc[k], r_vel[k], r_disp[k], table_accel[k])


def nsbc_step_reference(sos: np.ndarray, zi: np.ndarray, sections: np.ndarray,
                        gains: np.ndarray, drive_history: np.ndarray,
                        history_pos: np.ndarray, out: np.ndarray, r_acc: float,
                        r_vel: float, r_disp: float, table_accel: float) -> float:
    """Plain-Python reference of :func:`nsbc_step` (same arithmetic, same order)."""
    s = [int(v) for v in sections]
    u_r = float(gains[0]) * r_acc + float(gains[1]) * r_vel + float(gains[2]) * r_disp \
        + sos_step_reference(sos, zi, s[_FF0], s[_FF1], r_disp)
    pos = int(history_pos[0])
    model_accel = sos_step_reference(sos, zi, s[_MOD0], s[_MOD1], float(drive_history[pos]))
    sigma = table_accel - model_accel
    u_sigma = sos_step_reference(sos, zi, s[_SIG0], s[_SIG1], sigma)
    u_e = 0.0
    if s[_ERR1] > s[_ERR0]:
        u_e = sos_step_reference(sos, zi, s[_ERR0], s[_ERR1], r_acc - table_accel)
    drive = u_r + u_sigma + u_e
    drive_history[pos] = drive
    history_pos[0] = (pos + 1) % drive_history.shape[0]
    out[:] = (drive, u_r, u_sigma, u_e, model_accel, sigma)
    return drive


def pack_design(design: ControllerDesign) -> dict[str, np.ndarray]:
    """The flat arrays a controller steps: ``sos``, ``sections``, ``gains``, ``delay_samples``.

    All filters (feedforward remainder, model, K_sigma, optional K_e) are
    stacked into one SOS array; ``sections`` gives each one's range.
    """
    blocks = [design.feedforward_sos, design.model_sos, design.sigma_sos]
    if design.error_sos is not None:
        blocks.append(design.error_sos)
    bounds = np.cumsum([0] + [b.shape[0] for b in blocks])
    sections = np.zeros(8, dtype=np.int64)
    sections[: 2 * len(blocks)] = np.repeat(bounds, 2)[1:-1]
    return {
        "sos": np.ascontiguousarray(np.vstack(blocks), dtype=np.float64),
        "sections": sections,
        "gains": np.array([design.q_acc, design.q_vel, design.q_disp]),
        "delay_samples": np.array(design.model_delay_samples, dtype=np.int64),
    }


class NsbcController:
    """A designed NSBC/IBC controller with its state, stepped once per sample.

    Parameters
    ----------
    design
        The discrete controller (see :func:`nsbc_rt.control.design.design_controller`).
    kernel
        ``"numba"`` (compiled, the default) or ``"python"`` (reference).
    """

    def __init__(self, design: ControllerDesign | None, kernel: str = "numba", *,
                 packed: dict[str, np.ndarray] | None = None):
        if kernel not in ("numba", "python"):
            raise ValueError(f"kernel must be 'numba' or 'python', not {kernel!r}")
        self.design = design
        self.kernel = kernel
        if packed is None:
            if design is None:
                raise ValueError("a design or packed arrays are needed")
            packed = pack_design(design)
        self.sos = np.ascontiguousarray(packed["sos"], dtype=np.float64)
        self.sections = np.ascontiguousarray(packed["sections"], dtype=np.int64)
        self.gains = np.ascontiguousarray(packed["gains"], dtype=np.float64)
        self.zi = np.zeros((self.sos.shape[0], 2))
        self.drive_history = np.zeros(int(packed["delay_samples"]))
        self.history_pos = np.zeros(1, dtype=np.int64)
        #: outputs of the last step: drive, u_r, u_sigma, u_e, model accel, sigma
        self.out = np.zeros(OUT_SIZE)
        self._step = nsbc_step if kernel == "numba" else nsbc_step_reference

    @classmethod
    def from_packed(cls, packed: dict[str, np.ndarray], kernel: str = "numba",
                    source: str = "design") -> NsbcController:
        """A controller from :func:`pack_design` arrays (e.g. loaded from a plan file).

        Raises
        ------
        PlanError
            If an array fails :func:`nsbc_rt.rt.plan.validate_packed` (named with
            ``source``).
        """
        validate_packed(packed, source)
        return cls(None, kernel, packed=packed)

    def reset(self) -> None:
        """Return every filter state and the drive history to rest."""
        self.zi[:] = 0.0
        self.drive_history[:] = 0.0
        self.history_pos[0] = 0
        self.out[:] = 0.0

    def step(self, r_acc: float, r_vel: float, r_disp: float, table_accel: float) -> float:
        """Compute the drive for one sample.

        Real-time: no allocation beyond the returned float, no I/O; the parts
        of the drive are left in :attr:`out`.

        Parameters
        ----------
        r_acc, r_vel, r_disp
            Reference acceleration [m/s^2], velocity [m/s], displacement [m].
        table_accel
            Measured table acceleration [m/s^2].

        Returns
        -------
        float
            Drive u [m].
        """
        return self._step(self.sos, self.zi, self.sections, self.gains, self.drive_history,
                          self.history_pos, self.out, r_acc, r_vel, r_disp, table_accel)

    def run(self, r_acc: np.ndarray, r_vel: np.ndarray, r_disp: np.ndarray,
            table_accel: np.ndarray) -> dict[str, np.ndarray]:
        """Replay whole arrays through the controller (offline; continues the state).

        Returns
        -------
        dict
            ``drive``, ``u_r``, ``u_sigma``, ``u_e``, ``model_accel``, ``sigma`` arrays.
        """
        arrays = [np.ascontiguousarray(a, dtype=np.float64)
                  for a in (r_acc, r_vel, r_disp, table_accel)]
        n = arrays[0].shape[0]
        if any(a.shape != (n,) for a in arrays):
            raise ValueError("reference and measurement arrays must be 1-D of equal length")
        outputs = np.zeros((n, OUT_SIZE))
        if self.kernel == "numba":
            nsbc_run(self.sos, self.zi, self.sections, self.gains, self.drive_history,
                     self.history_pos, *arrays, outputs)
        else:
            for k in range(n):
                nsbc_step_reference(self.sos, self.zi, self.sections, self.gains,
                                    self.drive_history, self.history_pos, outputs[k],
                                    float(arrays[0][k]), float(arrays[1][k]),
                                    float(arrays[2][k]), float(arrays[3][k]))
        self.out[:] = outputs[-1] if n else self.out
        return {name: outputs[:, i].copy() for i, name in enumerate(OUTPUT_NAMES)}
