"""Constants of the moving-reference influence lines (:mod:`railopt.influence`)."""

#: Target scan spacing of the MR-IL grid, m (the actual one divides the axle spacing).
DX_TARGET_M = 0.05
#: Most scans over a span: a longer span gets a coarser grid. The lines' unknowns, and
#: the per-run normal equations the bootstrap keeps, grow with the scans; at 0.05 m a
#: 60 m span had more than the 1000 unknowns for which they are kept (spans up to 30 m
#: keep 0.05 m).
MAX_SPAN_SCANS = 600
#: Degree of the per-run nuisance polynomial in x (the AP's detrending leaves a
#: quadratic in time per axle, so differences of axles leave a quadratic in x).
NUISANCE_DEGREE = 2
#: Half-width of the transition zone at each abutment where the cross MR-IL may be
#: non-zero although one of its two points is off the deck (rail continuity), m.
CROSS_MARGIN_M = 1.0
#: Segments of the cubic spline of the bridge part of J⁰ (resolution L/12: ample for a
#: deflection line, too coarse to mimic the local compliance step at an abutment).
BRIDGE_SEGMENTS = 12
#: Length of track before the bridge whose mean AP identifies the track, m.
TRACK_SIGNATURE_M = 60.0
#: Least relative spread (SD) of the runs' axle loads for the weights route.
MIN_LOAD_SPREAD = 0.01
#: Least share of the axles' off-bridge difference that the track compliance times their
#: dynamic loads must explain for the cross routes to use the dynamic loads (and for the
#: within-bogie refinement to be kept). Measured: 0.81-0.99 on clean data of three
#: configurations and the independent samples (refined properties); 0.52-0.58 on the
#: noisy blind test, where the fit is the sensor noise that the AP and the wheelset's
#: inertia term share (c 10 times too small), and below 0.3 for a half-car.
MIN_COMPLIANCE_R2 = 0.7
#: Number of bootstrap replicates over runs.
N_BOOT = 100
#: Fewest runs a batch needs for its bootstrap intervals: resampling one or two runs
#: gives one or three distinct replicates, an interval of (nearly) zero width that
#: would claim a certainty a single crossing does not have.
MIN_BOOT_RUNS = 3
ROUTES = ("raw", "cross", "cross-gls", "weights", "profile")
#: Cut-off wavelength, as a fraction of the span, of the low-pass under the mid-span
#: reading of the best-estimate lines.
MID_LOWPASS_FRACTION = 0.5
