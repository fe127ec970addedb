"""Pirqa services."""
