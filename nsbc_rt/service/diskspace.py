"""Free space for a run's log: an upper bound of its MCAP size, and the check before ARM.

:func:`expected_log_bytes` bounds what the logger (:mod:`nsbc_rt.service.mcap_log`) writes
for a run from the layout of its records, as if compression saved nothing: noise
compresses poorly, and zstd never grows a chunk by more than :data:`ZSTD_GROWTH`.
docs/LOGGING.md compares the bound with the size measured on a real run.
:func:`check_log_space` compares the bound, plus a margin, with the free space of the run
folder's file system and raises :class:`LogSpaceError` when it does not fit. Not real-time.
"""

from __future__ import annotations

import errno
import math
import os
from dataclasses import dataclass
from pathlib import Path

from nsbc_rt.errors import NsbcError
from nsbc_rt.rt.ring import N_FIELDS
from nsbc_rt.service.mcap_encode import plot_message_bound

#: an MCAP Message record without its data: opcode, length, channel, sequence, 2 times
MESSAGE_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8
#: one entry of a chunk's MessageIndex (log time, offset) [bytes]
INDEX_ENTRY = 16
#: per chunk: the Chunk header (with "zstd"), 3 MessageIndex headers, its ChunkIndex
CHUNK_OVERHEAD = 9 + 8 * 3 + 4 + 4 + 4 + 8 + 3 * (9 + 2 + 4) + 200
#: zstd's worst case on incompressible data: ZSTD_compressBound(n) ~ n + n/256 (+ frame)
ZSTD_GROWTH = 1.0 + 1.0 / 256
#: events, metadata (nsbc_run with its run_start, nsbc_summary), schemas, the footer
FIXED_BYTES = 256 * 1024
#: bytes of the manifest's JSON per reference sample when its size is not given:
#: 3 arrays (accel, vel, disp) of up to 24 characters and ", " per value
MANIFEST_BYTES_PER_SAMPLE = 3 * 26
_MIB = 1024 * 1024


class LogSpaceError(NsbcError, OSError):
    """The run folder has too little free space for the run's log (``errno`` ENOSPC)."""

    exit_code = 2

    def __init__(self, message: str):
        super().__init__(message)
        self.errno = errno.ENOSPC


@dataclass(frozen=True)
class LogSpace:
    """Outcome of :func:`check_log_space` (all in bytes).

    Attributes
    ----------
    free
        Free space of the run folder's file system for an unprivileged writer.
    expected
        Upper bound of the run's log (:func:`expected_log_bytes`).
    needed
        ``expected`` with the margin and the reserve.
    """

    free: int
    expected: int
    needed: int


def block_bytes(block_size: int = 50) -> int:
    """Bytes of one full ``/nsbc/samples`` message and its index entry [bytes]."""
    data = 4 + N_FIELDS * 8 * (block_size + 1)  # CDR header, per field length + column
    return MESSAGE_OVERHEAD + data + INDEX_ENTRY


def decimated_message_bytes() -> int:
    """Bytes of the longest ``/nsbc/samples_decimated`` message and its index entry [bytes]."""
    return MESSAGE_OVERHEAD + plot_message_bound() + INDEX_ENTRY


def expected_log_bytes(sample_rate_hz: float, n_samples: int, *,
                       manifest_bytes: int | None = None, block_size: int = 50,
                       decimated_rate_hz: float = 100.0, max_chunk_age_s: float = 0.5,
                       chunk_size: int = 256 * 1024) -> int:
    """Upper bound of the MCAP bytes the logger writes for one run.

    Sample blocks, decimated samples and their indexes at their uncompressed size (times
    :data:`ZSTD_GROWTH`), one partial block and one chunk's overhead per chunk (a chunk
    is closed every ``max_chunk_age_s`` or at ``chunk_size``), the attachments (the
    manifest; ``config.toml`` and the ``nsbc_manifest`` metadata, parts of the manifest, at
    most its size again; ``reference.npy``), and :data:`FIXED_BYTES` for the rest.

    Parameters
    ----------
    sample_rate_hz
        The loop's rate [Hz].
    n_samples
        Samples of the run (the reference's length) [-].
    manifest_bytes
        Size of the run's manifest file [bytes]; None estimates it at
        :data:`MANIFEST_BYTES_PER_SAMPLE` per sample.
    block_size, decimated_rate_hz, max_chunk_age_s, chunk_size
        The logger's settings [-], [Hz], [s], [bytes]
        (:class:`~nsbc_rt.service.mcap_log.McapLogger`).

    Returns
    -------
    int
        The bound [bytes].
    """
    if sample_rate_hz <= 0 or n_samples < 0:
        raise ValueError("sample_rate_hz must be > 0 and n_samples >= 0")
    duration_s = n_samples / sample_rate_hz
    samples = math.ceil(n_samples / block_size) * block_bytes(block_size)
    decimated = (math.ceil(duration_s * decimated_rate_hz) + 1) * decimated_message_bytes()
    chunks = 1 + math.ceil(max(duration_s / max_chunk_age_s, (samples + decimated) / chunk_size))
    partial = chunks * (block_bytes(1) + 4 + N_FIELDS * 8)  # a block cut at each chunk
    data = (samples + decimated + partial) * ZSTD_GROWTH + chunks * CHUNK_OVERHEAD
    if manifest_bytes is None:
        manifest_bytes = MANIFEST_BYTES_PER_SAMPLE * n_samples + 64 * 1024
    # manifest.json; config.toml and nsbc_manifest are parts of it; reference.npy
    attachments = 2 * manifest_bytes + 24 * n_samples + 1024
    return math.ceil(data + attachments + FIXED_BYTES)


def free_bytes(path: str | Path) -> int:
    """Free space [bytes] for an unprivileged writer on the file system of ``path`` (or of
    its nearest existing parent, for a folder not made yet)."""
    path = Path(path).absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


def check_log_space(run_dir: str | Path, sample_rate_hz: float, n_samples: int, *,
                    manifest_bytes: int | None = None, margin: float = 0.25,
                    reserve_bytes: int = 4 * _MIB, **logger_options: float) -> LogSpace:
    """Check that the run folder can hold the run's log; the daemon calls it on ARM.

    Parameters
    ----------
    run_dir
        Folder of the MCAP files.
    sample_rate_hz, n_samples, manifest_bytes
        See :func:`expected_log_bytes`.
    margin
        Fraction added to the bound (ramp-down rows after the reference, the header and
        attachments again in the part of a restarted logger) [-].
    reserve_bytes
        Space left free after the run [bytes].
    **logger_options
        ``block_size``, ``decimated_rate_hz``, ``max_chunk_age_s``, ``chunk_size`` of
        :func:`expected_log_bytes`.

    Returns
    -------
    LogSpace
        Free, expected and needed bytes.

    Raises
    ------
    LogSpaceError
        If the free space is below ``expected * (1 + margin) + reserve_bytes``; the message
        names both.
    """
    expected = expected_log_bytes(sample_rate_hz, n_samples, manifest_bytes=manifest_bytes,
                                  **logger_options)
    needed = math.ceil(expected * (1.0 + margin)) + int(reserve_bytes)
    free = free_bytes(run_dir)
    if free < needed:
        raise LogSpaceError(
            f"not enough free space for the run's log in {run_dir}: {free / _MIB:.1f} MiB "
            f"free, {needed / _MIB:.1f} MiB needed ({expected / _MIB:.1f} MiB for "
            f"{n_samples} samples at {sample_rate_hz:g} Hz, +{margin:.0%} margin, "
            f"+{reserve_bytes / _MIB:.1f} MiB reserve); free space or prune old runs "
            f"([daemon] keep_runs / keep_bytes)")
    return LogSpace(free, expected, needed)
