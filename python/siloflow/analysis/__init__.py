"""Measurements shared by every model (SPEC.md §5), each a class in the freud style:
configure, ``compute(trajectory)``, then read properties."""

from .velocity_profile import VelocityProfile

__all__ = ["VelocityProfile"]
