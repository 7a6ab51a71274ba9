"""AMCL: likelihood field, odometry motion model, KLD-sampling particle filter (seed §2.3, §4.3)."""

from .field import FieldParams, LikelihoodField, distance_field
from .filter import (
                     Amcl,
                     AmclError,
                     ParticleFilter,
                     UpdateResult,
                     beam_endpoints,
                     motion_noise,
                     odometry_increment,
                     warm_up,
)
from .odom_buffer import TOO_OLD, WAIT, OdomBuffer

__all__ = [
                     "TOO_OLD",
                     "WAIT",
                     "Amcl",
                     "AmclError",
                     "FieldParams",
                     "LikelihoodField",
                     "OdomBuffer",
                     "ParticleFilter",
                     "UpdateResult",
                     "beam_endpoints",
                     "distance_field",
                     "motion_noise",
                     "odometry_increment",
                     "warm_up",
]
