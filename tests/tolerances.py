"""The one table of numeric tolerances used by the tests, each with its reason."""

# float64 arithmetic on O(1) quantities, a few operations deep
EXACT = 1e-9
# central finite differences with h = 1e-6 on smooth functions: error ~ h^2 * f''' + eps/h ~ 1e-9..1e-7
FD_JACOBIAN = 1e-5
# Bilinear interpolation of an EDT-built SDF vs the analytic distance: the EDT measures
# between cell centres, so the error is bounded by ~one cell (half a cell each side of the surface)
SDF_CELLS = 1.0
