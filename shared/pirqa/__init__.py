"""Pirqa: restore eroded archaeological structures in point clouds through MCOP images."""

__version__ = "0.1.0"
