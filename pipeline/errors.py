"""The errors flexid raises on purpose. The CLI prints them as one clear message and exits non-zero."""


class FlexidError(Exception):
    """Base class: a problem the user can act on (bad input, bad parameter, non-physical rig)."""

    exit_code = 2


class ParamsError(FlexidError):
    """params.yaml has an unknown key, a wrong type or an out-of-range value."""


class PhysicsError(FlexidError):
    """The rig described by the parameters cannot stand up (it would collapse under gravity)."""


class SimulationError(FlexidError):
    """The solver failed, or the simulated rig left the physically plausible range."""


class IngestError(FlexidError):
    """A raw log is missing, truncated, corrupt, or does not hold what its mapping says."""
