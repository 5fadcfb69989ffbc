"""Domain errors. Every message says what was expected and what was given.

The server maps each class to one HTTP status (a 4xx for input errors, never a 500).
"""

from __future__ import annotations


class MimicGraspError(Exception):
    """Base class of every error the core raises on purpose."""


class InvalidInputError(MimicGraspError, ValueError):
    """A caller-supplied value is outside what the core supports."""


class InvalidObjectError(InvalidInputError):
    """Unknown object shape, or a scale or pose out of the supported range."""


class InvalidMeshError(InvalidObjectError):
    """An uploaded mesh that cannot be read, is not a solid, or is out of the limits."""


class UnknownMeshError(InvalidObjectError):
    """A mesh id this process does not hold (never uploaded here, or evicted): the server
    answers 404 with its own problem type, and the SDK uploads again."""


class InvalidHandError(InvalidInputError):
    """Finger scales of the wrong shape or outside the supported range."""


class ReferenceFormatError(InvalidInputError):
    """A reference clip (JSON or BVH) is malformed or lacks required bones or fields."""


class SimulationDiverged(MimicGraspError):
    """The physics produced NaN or exploding velocities; the rollout is not trustworthy."""


class SimulationFailed(MimicGraspError):
    """MuJoCo itself stopped the simulation with a fatal error (mju_error, e.g. its stack
    arena exhausted): the numpy path's mujoco.FatalError and the compiled step's guard
    (_step.c) both become this, and the process goes on serving."""


class PolicyOutputError(MimicGraspError):
    """A policy answered something other than 20 finite DoF velocities: the policy's fault,
    not the caller's (the server answers 500, never 4xx)."""


class RolloutTimeout(MimicGraspError):
    """A rollout passed the deadline its caller gave it (the server's per-request limit)."""
