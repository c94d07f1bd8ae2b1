"""Errors raised by the simulator."""


class SimulationError(RuntimeError):
    """A mechanics solve failed (no convergence, NaN, infeasible pins): the state it would return is wrong."""


class RetractionAborted(RuntimeError):
    """A retraction was stopped between load steps (emergency stop); the tissue state is unchanged."""
