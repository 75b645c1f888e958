"""Rig daemon, devices and the command line."""

from importlib.metadata import version

__version__ = version("rsgs-rig")
