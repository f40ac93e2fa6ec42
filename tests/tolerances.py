"""The one table of numeric tolerances used by the tests, each with its reason."""

# float64 arithmetic on O(1) quantities, a few operations deep
EXACT = 1e-9
# central finite differences with h = 1e-6 on smooth functions: error ~ h^2 * f''' + eps/h ~ 1e-9..1e-7
FD_JACOBIAN = 1e-5
# Bilinear interpolation of an EDT-built SDF vs the analytic distance: the EDT measures
# between cell centres, so the error is bounded by ~one cell (half a cell each side of the surface)
SDF_CELLS = 1.0
# Unicycle refinement (planner.refine): node states vs exact-arc integration of the controls over
# <= 100 intervals. Per interval: RK4 = Simpson's rule on v cos(theta(t)), error <= v w^4 dt^5/2880
# ~ 1e-7 m, plus IPOPT's constraint tolerance 1e-8; accumulated over the chain: < 1e-5 m / rad
UNICYCLE_RK4 = 1e-5
# Clearance constraint uses a cubic B-spline of the SDF lattice, checks use the bilinear SDF:
# they agree at lattice points and differ by O(res^2 * curvature) ~ 1e-3 m at 5 cm cells
SDF_BSPLINE_VS_BILINEAR = 5e-3
# Sphere-tracing reference for ray hits: it stops 1e-10 m from the surface, which along a ray at
# grazing incidence leaves up to ~sqrt(2·r·1e-10) ~ 1e-5 m for radii <= 1 m; 1e-4 m covers it
RAY_TRACE_ORACLE = 1e-4
# Gap width from 1°-resolution LiDAR returns: a gap edge is only known to within the spacing of
# neighbouring beams on the wall, range·Δθ at the scan distance (the acceptance bound), in
# units of beam steps
LIDAR_BEAM_STEPS = 1.0
# (5.2) with p = 0.33: the thesis/issue quotes s_f = 0.5 -> 0.795 (0.5**0.33 = 0.79554 rounds to it)
SHAPING_QUOTED = 1e-3
# GPMP2 obstacle hinge is a soft cost (σ_obs = 0.02 m): at the optimum the body may sit inside the
# ε band by the amount where the hinge gradient balances the GP-prior/formation terms; observed
# ≤ 1.6 cm on the bundled ch5_gp cases, 3 cm leaves margin for platform float differences
GPMP2_EPS_BAND = 0.03
# Planner optimum vs an analytic optimum (straight line / recovered velocity): LM stops at a relative
# cost decrease of 1e-3 and the tight end priors (σ = 1e-3 m) leave ~σ² relative offsets: 1e-4 m
GPMP2_OPTIMUM = 1e-4
# Quadrotor axis: exact ZOH discretisation (matrix exponential) vs RK4 with h = 1e-4 s over 2 s:
# RK4 global error ~ h^4 * |A|^5 * T ~ 1e-16 * 5^5 * 2 ~ 1e-12; plus rounding over 2e4 steps ~ 1e-12
QUAD_ZOH_VS_RK4 = 1e-9
# SPEC §3.5 acceptance: 2WMR stops within 2 cm of the goal point; lateral error on y = x below 1 cm
GOAL_STOP_M = 0.02
LINE_LATERAL_M = 0.01
# SPEC §1.2: linear quadrotor model valid while |roll|, |pitch| < 10°
TILT_LIMIT_DEG = 10.0
# Tracker follower on loopback Zenoh at x12 sim time: neighbour states arrive every 50 ms wall (0.6 s team
# time) and are extrapolated with their velocity; observed slot error while moving <= 5 cm; 0.15 m keeps the
# check well below the 1 m formation spacing
FOLLOWER_OFFSET_MOVING_M = 0.15
# Follower at rest on its final slot: TSMC goal radius 5 cm plus the neighbours' own stop errors (<= 5 cm)
FOLLOWER_OFFSET_FINAL_M = 0.1
# External (zenoh) state source: odometry and commands each cross Zenoh (a few ms wall = tens of ms team
# time at x12) on top of the TSMC goal radius: 0.1 m
EXTERNAL_SOURCE_END_M = 0.1
# Quadrotor tracker (fast TSMC, thesis gains) 10 s of team time after its trajectory came to rest: observed
# < 1e-7 m (finite-time convergence); 1 cm leaves room for a loaded machine (late control steps)
QUAD_TRACKER_END_M = 0.01
