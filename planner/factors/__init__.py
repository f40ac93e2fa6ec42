"""GPMP2 factors: each a pure numpy error + Jacobian function with a thin GTSAM wrapper (see :mod:`.base`)."""
from .base import custom, linear, whitener
from .formation import formation_error, formation_factor, formation_linear_factor
from .gp_prior import gp_prior_error, gp_prior_factor, gp_prior_linear_factor
from .obstacle import check_coefficients, hinge, interpolate_positions, obstacle_error
from .priors import prior_selector, state_prior_error, state_prior_factor, state_prior_linear_factor
from .separation import separation_error, separation_hinge
from .velocity_limit import velocity_limit_error

__all__ = [
    "custom", "linear", "whitener",
    "formation_error", "formation_factor", "formation_linear_factor",
    "gp_prior_error", "gp_prior_factor", "gp_prior_linear_factor",
    "check_coefficients", "hinge", "interpolate_positions", "obstacle_error",
    "prior_selector", "state_prior_error", "state_prior_factor", "state_prior_linear_factor",
    "separation_error", "separation_hinge", "velocity_limit_error",
]
