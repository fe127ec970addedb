"""Jobs: submit (with Idempotency-Key), read, cancel, retry. The state machine is pirqa.jobs."""
