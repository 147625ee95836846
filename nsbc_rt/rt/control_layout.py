"""The control block's layout, without numpy: its magic, version, sizes and int64 fields.

One source for :mod:`nsbc_rt.rt.control_block` (which maps the record as a numpy
structured array) and :mod:`nsbc_rt.rt.halt` (which an emergency stop uses
without importing numpy), and the name of a rig's block in shared memory.
"""

from __future__ import annotations

from pathlib import Path

MAGIC = 0x4E5342434354524C  # "NSBCCTRL"
VERSION = 3
#: bytes reserved for the status record (room for 64 int64 fields)
RECORD_BYTES = 512
TEXT_BYTES = 4096

#: the status record's fields, in memory order (all int64)
CONTROL_FIELDS = (
    "magic", "version",
    "cmd_seq",          # sequence number of the newest command (daemon) [-]
    "cmd_code",         # its Command code [-]
    "ack_seq",          # the newest command the loop has answered [-]
    "ack_ok",           # 1 if it was accepted [-]
    "state",            # the loop's State code [-]
    "run_id",           # the run being played (or last played) [-]
    "sample",           # reference samples played in this run [-]
    "total",            # reference samples loaded [-]
    "overruns",         # overrun cycles in this run [-]
    "missed",           # missed deadlines in this run [-]
    "fault_flags",      # FAULT_* bits latched in this run [-]
    "heartbeat",        # cycles since the loop started (advances every sample) [-]
    "loop_pid",         # the hard loop's process id [-]
    "trip_sample",      # ring sample count of the first trip [-]
    "resyncs",          # re-anchorings of the pacing after a command [-]
    "max_consecutive_overruns",  # the longest run of overruns seen [-]
    # the priority channel: stop and abort bypass the command mailbox (see request_halt)
    "stop_seq",         # bumped by whoever asks for a stop (daemon, estop) [-]
    "abort_seq",        # bumped by whoever asks for an abort [-]
    "stop_served",      # the newest stop_seq the loop has acted on [-]
    "abort_served",     # the newest abort_seq the loop has acted on [-]
    "daemon_pid",       # the daemon that owns this block [-]
    "log_fault",        # the logger's write error (an errno, > 0), 0 while the log is well [-]
    "stall_ns",         # the longest wake-up lateness seen in this run [ns]
)
#: byte offset of each field in the block (each an int64 at 8 * index)
OFFSETS = {name: 8 * i for i, name in enumerate(CONTROL_FIELDS)}


def control_block_path(shm_dir: str | Path, rig: str) -> Path:
    """The control block of rig ``rig``: ``<shm_dir>/nsbc-<rig>-control``."""
    return Path(shm_dir) / f"nsbc-{rig}-control"
