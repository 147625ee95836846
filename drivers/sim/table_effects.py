"""Table/actuator effects of ``[plant.table]`` as kernel helpers (docs/TABLE_EFFECTS.md).

Inlined into the plant kernel of :mod:`nsbc_rt.drivers.sim.plant` by numba (and run as
plain Python by its reference); they read the packed parameters ``P_MODE_*``,
``P_BEARING_*`` of :mod:`nsbc_rt.drivers.sim.layout` from the kernel buffer.
"""

from __future__ import annotations

import math

from numba.extending import register_jitable

from nsbc_rt.drivers.sim.layout import (
    P_BEARING_FRICTION,
    P_BEARING_VEL,
    P_MODE_ENABLED,
    P_MODE_FORCE_REF,
    P_MODE_ZETA_LARGE,
    P_MODE_ZETA_SMALL,
    X_ACT_DRIVE,
)


@register_jitable
def table_drive(buf, x_off, u):
    """The drive the table responds to [m]: q of the actuator mode, or u without it.

    Real-time: pure arithmetic.
    """
    if buf[P_MODE_ENABLED] != 0.0:
        return buf[x_off + X_ACT_DRIVE]
    return u


@register_jitable
def bearing_force(buf, table_vel):
    """-F_b tanh(v0 / v_b): smoothed Coulomb friction of the bearings [N].

    Real-time: pure arithmetic.
    """
    friction = buf[P_BEARING_FRICTION]
    if friction == 0.0:
        return 0.0
    return -friction * math.tanh(table_vel / buf[P_BEARING_VEL])


@register_jitable
def mode_damping(buf, force):
    """zeta_a(F) = zeta_s + (zeta_l - zeta_s) x / (1 + x), x = (F / F_ref)^2 [-].

    Real-time: pure arithmetic.
    """
    x = force / buf[P_MODE_FORCE_REF]
    x = x * x
    return buf[P_MODE_ZETA_SMALL] + (buf[P_MODE_ZETA_LARGE] - buf[P_MODE_ZETA_SMALL]) * x / (
        1.0 + x)
