"""The audit log: who did what, readable by operators."""
