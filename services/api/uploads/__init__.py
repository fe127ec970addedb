"""Uploads of clouds up to tens of GB: create, send parts (each retryable), commit.

The API never holds more than one chunk of a part in memory: a part's body is streamed to a
spool file (in memory up to 1 MiB, on disk beyond) while its sha256 is computed, then handed to
the object store. Big clients can skip the API for the bytes: each part can be sent to a
short-lived presigned URL instead (the store's own for S3, the API's signed blob route for the
local store). Commit checks that every part is there with the right size, joins them, and
compares the whole object's sha256 (streamed from the store) with the one declared at create.
"""
