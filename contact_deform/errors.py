"""Typed errors. Each message says what was expected and what arrived."""


class ContactDeformError(Exception):
    """Base of every error this package raises on purpose."""


class ConfigError(ContactDeformError):
    """A configuration file or parameter is missing, malformed or out of range."""


class SceneError(ContactDeformError):
    """A scene cannot be built or does not match what was asked."""


class MeshError(ContactDeformError):
    """A mesh is malformed (inverted tets, open surface, bad indices)."""


class CheckpointError(ContactDeformError):
    """A model file is missing, truncated, malformed, or for another scene."""


class DataError(ContactDeformError):
    """A training-sample directory or file is missing or malformed."""


class SolverError(ContactDeformError):
    """A numerical solve failed (non-finite values, no convergence where required)."""


class BagError(ContactDeformError):
    """An MCAP bag is unreadable, truncated or not what rosbag2 writes."""
