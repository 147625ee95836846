"""System identification of the table in its stick state (paper Section 4.1).

Design time only: nothing here runs per sample.  The workflow of
``nsbc-rt identify``:

1. :mod:`~nsbc_rt.sysid.excitation`: a band-limited random drive (default
   0.1-50 Hz), at rest at both ends;
2. :mod:`~nsbc_rt.sysid.acquire`: played open loop (controller mode
   ``"open_loop"``: drive = reference displacement) on the configured driver,
   in process or through the daemon;
3. :mod:`~nsbc_rt.sysid.frf`: H1 estimate of table displacement over drive
   with Welch averaging, and the coherence;
4. :mod:`~nsbc_rt.sysid.fit`: (a) the physical parameters c0, k0, c_i, k_i of
   the stick-state model (eq 20-21) given the masses, by nonlinear least
   squares; (b) a rational G0d of chosen orders (eq 28: 2/4) by
   Sanathanan-Koerner iterations;
5. :mod:`~nsbc_rt.sysid.identify`: the files (``frf.npz``, ``model.toml``,
   ``frf.png``) and the summary.
"""
