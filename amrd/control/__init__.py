"""Tracking and control (seed §5.4-5.6): the path tracker, the proportional controller,
differential-drive kinematics and the duty-cycle model. Pure functions, no I/O."""

from .controller import (
                         ControlError,
                         body_speeds,
                         control_command,
                         duty_cycles,
                         heading_error,
                         keyboard_duty_cycles,
                         keyboard_keys,
                         keyboard_velocity,
                         seed_heading_error,
                         wheel_speed_from_duty_cycle,
                         wheel_speeds,
)
from .laws import ControlLaw, LawInput, LawOutput, RegulatedPurePursuit, SeedP, make_law
from .tracker import PathTracker, TrackerError, TrackerOutput

__all__ = ["ControlError", "body_speeds", "control_command", "duty_cycles", "heading_error", "keyboard_duty_cycles",
           "keyboard_keys", "keyboard_velocity", "seed_heading_error",
           "wheel_speed_from_duty_cycle", "wheel_speeds", "PathTracker", "TrackerError", "TrackerOutput",
           "ControlLaw", "LawInput", "LawOutput", "RegulatedPurePursuit", "SeedP", "make_law"]
