"""regtool: RGB-D registration for single-reference unseen-object 6D pose estimation."""
from regtool.api import absolute_pose, methods, register
from regtool.errors import InputError
from regtool.observation import Observation
from regtool.result import RegistrationResult

__all__ = ["InputError", "Observation", "RegistrationResult", "absolute_pose", "methods", "register"]
__version__ = "0.1.0"
