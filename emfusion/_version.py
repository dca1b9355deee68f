"""The package version (one place: pyproject.toml reads it, ``emfusion --version`` prints it)."""

__version__ = "0.6.0"
