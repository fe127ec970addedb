"""Named steps where a crash test may stop this process, to kill it there with -9.

``PIRQA_TEST_STOP_AT=<step>`` makes the process stop itself (``SIGSTOP``, every thread at
once) when it reaches that step; the test sees it stopped (state ``T`` in ``/proc``) and
kills it with ``SIGKILL``: a crash at exactly that step, with nothing run after it, no
``finally``, no rollback but the one the database does for a lost connection. Unset (always,
outside tests) a step costs one environment lookup. Only the steps of :data:`STEPS` exist:
another value is refused at start (:func:`check_env`).
"""

from __future__ import annotations

import os
import signal
import sys
import threading

from pirqa.errors import PirqaInputError

STOP_AT_ENV = "PIRQA_TEST_STOP_AT"

# the steps of an upload commit (services/api/uploads/service.py, pirqa.storage), in the API
COMMIT_BEFORE_COMPLETE = "upload.commit.before_complete"  # parts stored, nothing joined
COMPLETE_JOINED = "storage.complete_multipart.joined"  # object joined, multipart not ended
COMPLETE_ENDED = "storage.complete_multipart.ended"  # local store: ended, folder not removed
COMMIT_AFTER_COMPLETE = "upload.commit.after_complete"  # joined and ended, row not committed
# the end of a job's attempt (pirqa.queue.task), in a worker's pool process
JOB_ARTIFACT_STORED = "job.artifact.stored"  # an artifact's object stored, its row not written
JOB_BODY_DONE = "job.body.done"  # every artifact stored and recorded, the job not succeeded
JOB_SUCCEEDED = "job.succeeded"  # the job marked succeeded, its message not acknowledged
COMMIT_STEPS = (COMMIT_BEFORE_COMPLETE, COMPLETE_JOINED, COMPLETE_ENDED, COMMIT_AFTER_COMPLETE)
JOB_STEPS = (JOB_ARTIFACT_STORED, JOB_BODY_DONE, JOB_SUCCEEDED)
STEPS = COMMIT_STEPS + JOB_STEPS


def step(name: str) -> None:
    """Stop this process here if :data:`STOP_AT_ENV` names ``name``."""
    if os.environ.get(STOP_AT_ENV) == name:
        sys.stderr.write(f"pirqa: stopped at {name} ({STOP_AT_ENV})\n")
        sys.stderr.flush()
        # to this thread, not the process: a process-wide SIGSTOP may be taken by another
        # thread (the main one, asleep in its event loop) while this one runs on a few more
        # lines (seen in CI: the multipart folder renamed after "joined"); sent to itself the
        # thread stops on the way out of the call, and the group stop takes the rest with it
        signal.pthread_kill(threading.get_ident(), signal.SIGSTOP)


def check_env(env: dict[str, str] | None = None) -> str | None:
    """The armed step, if any; an unknown one is refused (a typo would test nothing)."""
    value = (os.environ if env is None else env).get(STOP_AT_ENV) or None
    if value is not None and value not in STEPS:
        raise PirqaInputError(f"unknown step {value!r}; one of {', '.join(STEPS)}",
                              source=STOP_AT_ENV)
    return value
