"""Structures: one wall or building of a site, with its footprint and expected height."""
