"""Sites: an excavation with its coordinate reference system."""
