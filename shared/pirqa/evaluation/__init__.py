"""The paper's evaluation protocol (§4.2): incomplete set, baselines, metrics, tables."""
