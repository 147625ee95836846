# nsbc_rt/msg/SampleBlock, version 1: channel /nsbc/samples (message encoding cdr, XCDR1 little-endian).
# One message holds n consecutive rows of the hard loop's sample ring (usually n = 50); every field
# is a sequence of n float64 in sample order, in the order of nsbc_rt.rt.ring.SAMPLE_FIELDS.
# Byte layout after the 4-byte encapsulation header (00 01 00 00), for field j = 0..N_FIELDS-1 (0..18):
#   offset j*(8 + 8n): uint32 n, 4 zero bytes, then n little-endian float64.
# MCAP Message.sequence of a block = events consumed from the event ring when it was written.
# MCAP log_time of a block = the wall-clock time of its first row (cycle_start_s mapped through the
# part's metadata monotonic_to_unix_ns); time_s holds the nominal time k / fs.
float64[] sample           # sample counter k since the start of the run [-]
float64[] time_s           # nominal sample time k / fs [s]
float64[] state            # daemon state code [-]
float64[] reference_accel  # r_acc [m/s^2]
float64[] reference_vel    # r_vel [m/s]
float64[] reference_disp   # r_disp [m]
float64[] table_accel      # measured table acceleration [m/s^2]
float64[] table_disp       # measured table displacement [m]
float64[] model_accel      # linear-model acceleration y_bar [m/s^2]
float64[] sigma            # nonlinear signal [m/s^2]
float64[] drive            # drive written to the driver u [m]
float64[] u_r              # feedforward part [m]
float64[] u_sigma          # nonlinear-signal feedback part [m]
float64[] u_e              # error feedback part [m]
float64[] wake_latency_us  # wake-up time minus deadline [us]
float64[] compute_us       # read -> step -> write -> push time of the previous sample [us]
float64[] fault_flags      # supervisor flags of this sample (bit field) [-]
float64[] overruns         # overruns counted so far in this run [-]
float64[] cycle_start_s    # CLOCK_MONOTONIC when the sample's cycle started (after its wait) [s]
