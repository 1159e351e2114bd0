"""EAMP: event-adaptive motion planning (CLI, launcher, experiments)."""

__version__ = "0.1.0"
