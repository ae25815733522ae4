"""The package version (one place; nothing imports it upward from the package root)."""

__version__ = "0.2.0"
