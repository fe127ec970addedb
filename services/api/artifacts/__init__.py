"""Artifacts: the files a job produced, downloaded through short-lived presigned URLs."""
