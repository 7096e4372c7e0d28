"""The package version, in a module of its own (bottom layer) so that any layer can read it
without importing the package's ``__init__``, which imports every layer."""

__version__ = "0.1.0"
