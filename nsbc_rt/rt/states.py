"""The daemon's run states and the transitions commands may cause.

::

    IDLE --load--> LOADED --arm--> ARMED --start--> RUNNING --(end|stop)--> RAMP_DOWN --> IDLE
      ^  <-unload--   |  <-disarm--   |                 |  any fault               |
      |               +---------------+-----------------+-------------> RAMP_DOWN -+-> FAULT
      +-------------------------- clear (only from FAULT) -----------------------------+

The drive is exactly zero in IDLE, LOADED, ARMED and FAULT.  ``stop`` and
``abort`` are accepted in every state, never refused: from RUNNING they ramp
down (``abort`` with the faster abort limits, and it switches a stop's ramp
in progress to them), from ARMED they disarm (a later start is refused
until the operator arms again), elsewhere the table is already at rest.  A
run stopped or aborted ends in IDLE only if nothing tripped; a fault always
ends in FAULT, which only ``clear`` leaves.
"""

from __future__ import annotations

from enum import IntEnum

from nsbc_rt.errors import NsbcError


class State(IntEnum):
    """Run state of the hard loop (its integer code goes into every ring row)."""

    IDLE = 0
    LOADED = 1
    ARMED = 2
    RUNNING = 3
    RAMP_DOWN = 4
    FAULT = 5


class Command(IntEnum):
    """Commands the daemon passes to the hard loop."""

    LOAD = 1
    UNLOAD = 2
    ARM = 3
    DISARM = 4
    START = 5
    STOP = 6
    ABORT = 7
    CLEAR = 8
    SHUTDOWN = 9


class IllegalTransitionError(NsbcError, ValueError):
    """A command that the current state does not allow (the reason says why)."""

    exit_code = 2


#: state -> {command: next state}
TRANSITIONS: dict[State, dict[Command, State]] = {
    State.IDLE: {Command.LOAD: State.LOADED, Command.SHUTDOWN: State.IDLE,
                 Command.STOP: State.IDLE, Command.ABORT: State.IDLE},
    State.LOADED: {Command.LOAD: State.LOADED, Command.UNLOAD: State.IDLE,
                   Command.ARM: State.ARMED, Command.SHUTDOWN: State.IDLE,
                   Command.STOP: State.LOADED, Command.ABORT: State.LOADED},
    State.ARMED: {Command.DISARM: State.LOADED, Command.START: State.RUNNING,
                  Command.UNLOAD: State.IDLE, Command.SHUTDOWN: State.IDLE,
                  Command.STOP: State.LOADED, Command.ABORT: State.LOADED},
    State.RUNNING: {Command.STOP: State.RAMP_DOWN, Command.ABORT: State.RAMP_DOWN,
                    Command.SHUTDOWN: State.RAMP_DOWN},
    State.RAMP_DOWN: {Command.SHUTDOWN: State.RAMP_DOWN, Command.STOP: State.RAMP_DOWN,
                      Command.ABORT: State.RAMP_DOWN},
    State.FAULT: {Command.CLEAR: State.IDLE, Command.SHUTDOWN: State.FAULT,
                  Command.STOP: State.FAULT, Command.ABORT: State.FAULT},
}

_WHY = {
    Command.LOAD: "a reference can be loaded only in IDLE or LOADED",
    Command.UNLOAD: "only a LOADED or ARMED reference can be unloaded",
    Command.ARM: "arming needs a LOADED reference",
    Command.DISARM: "only an ARMED table can be disarmed",
    Command.START: "a run starts only from ARMED",
    Command.CLEAR: "only a FAULT can be cleared",
}


def next_state(state: State, command: Command) -> State:
    """The state ``command`` leads to from ``state``.

    Raises
    ------
    IllegalTransitionError
        With the reason, if ``state`` does not allow ``command``.
    """
    try:
        return TRANSITIONS[State(state)][Command(command)]
    except KeyError:
        reason = _WHY.get(Command(command), "not allowed")
        raise IllegalTransitionError(f"cannot {Command(command).name.lower()} in "
                                f"{State(state).name}: {reason}") from None


def drive_allowed(state: State) -> bool:
    """True only in the states where the drive may be non-zero."""
    return state in (State.RUNNING, State.RAMP_DOWN)
