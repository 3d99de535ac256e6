"""Errors raised for bad input and for estimations that cannot succeed.

Every error a user can provoke derives from :class:`BurstDepthError`; the CLI
prints its message on one line and exits non-zero, never with a traceback.
"""


class BurstDepthError(Exception):
    """Base class of the errors burstdepth reports to its user."""


class BurstInputError(BurstDepthError, ValueError):
    """The input cannot be used: missing or unreadable files, bad intrinsics,
    too few frames, frames of different sizes."""


class ReconstructionError(BurstDepthError, RuntimeError):
    """The burst was read, but the geometry cannot be estimated from it:
    no texture to track, no camera motion, a degenerate bundle adjustment."""


class TooLittleParallaxError(ReconstructionError):
    """The cameras were solved but barely translate: no depth can be seen (a tripod, a pure rotation).

    Attributes:
        reconstruction: the bundle adjustment's solution (types.Reconstruction): its rotations hold, its
            translations and sparse depths are noise.
    """

    def __init__(self, message: str, reconstruction):
        super().__init__(message)
        self.reconstruction = reconstruction
