"""The package's version (also in pyproject.toml; tests/test_layout.py checks they agree), in a
module of its own so that the run report can name it without importing the package's root."""

__version__ = "0.1.0"
