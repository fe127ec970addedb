"""API keys: made and hashed here, checked on every request."""
