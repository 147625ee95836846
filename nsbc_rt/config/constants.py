"""Physical constants shared by the config, the records and the identification."""

from __future__ import annotations

#: standard gravity [m/s^2]
GRAVITY_MPS2 = 9.80665

#: the largest scale factor of a reference (``--scale``, ``load``'s ``scale``) [-]; a
#: scale is > 0 (a negative one would play the record with inverted polarity)
MAX_SCALE = 10.0
