"""``pirqa.faults``: the crash tests' stop points are off unless armed, and only known ones arm."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from pirqa import faults
from pirqa.errors import PirqaInputError


def test_an_unarmed_step_does_nothing_and_an_unknown_one_is_refused(monkeypatch) -> None:
    monkeypatch.delenv(faults.STOP_AT_ENV, raising=False)
    assert faults.check_env() is None
    for name in faults.STEPS:
        faults.step(name)  # would stop this process if armed
    assert faults.check_env({faults.STOP_AT_ENV: faults.COMPLETE_JOINED}) == \
        faults.COMPLETE_JOINED
    with pytest.raises(PirqaInputError, match="unknown step 'upload.comit'"):
        faults.check_env({faults.STOP_AT_ENV: "upload.comit"})


def test_an_armed_step_stops_the_process_there() -> None:
    code = ("from pirqa import faults; print('before', flush=True); "
            "faults.step(faults.COMMIT_AFTER_COMPLETE); print('after', flush=True)")
    env = {**os.environ, faults.STOP_AT_ENV: faults.COMMIT_AFTER_COMPLETE}
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        _pid, status = os.waitpid(proc.pid, os.WUNTRACED)
        assert os.WIFSTOPPED(status) and os.WSTOPSIG(status) == signal.SIGSTOP
    finally:
        proc.kill()
    out, err = proc.communicate(timeout=30)
    assert out == "before\n"  # killed at the step: nothing after it ran
    assert "stopped at upload.commit.after_complete" in err
