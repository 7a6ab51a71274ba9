"""AMCL: likelihood field, odometry motion model, KLD-sampling particle filter (seed §2.3, §4.3)."""

from .field import LikelihoodField, distance_field, log_pz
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
                     "LikelihoodField",
                     "OdomBuffer",
                     "ParticleFilter",
                     "UpdateResult",
                     "beam_endpoints",
                     "distance_field",
                     "log_pz",
                     "motion_noise",
                     "odometry_increment",
                     "warm_up",
]
