"""Shared test fixtures beyond the bus: stand-in servers, tiny models (filled in by issues)."""
