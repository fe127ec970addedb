"""Webhooks: a team's URLs get a signed POST when one of its jobs ends (outbox in the database)."""
