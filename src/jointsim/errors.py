"""The errors jointsim reports to users. Each names the file, the field and what is allowed."""


class JointsimError(Exception):
    """Base class: an error with a message meant for the user, printed without a traceback."""


class ScenarioError(JointsimError):
    """A scenario file or a command-line override is malformed or out of range."""


class ModelError(JointsimError):
    """A drivetrain MJCF lacks a named element or has a non-physical parameter."""


class ProfileError(JointsimError):
    """A tool speed profile cannot be built for the chosen joint (a plateau would be negative)."""


class DesignError(JointsimError):
    """A controller structure cannot be designed for the given drivetrain."""
