"""The trainer's multi-process runs: ``PIRQA_TRAIN_PROCESSES`` > 1 trains through torchrun.

:func:`train_with_torchrun` is the drop-in for :func:`pirqa.train.train` in the ``train`` job
when the trainer has several GPUs (one rank per GPU; gloo ranks on a CPU): the run's inputs go
to a folder of the attempt (:func:`pirqa.train_dist.write_run`), ``torchrun --nproc_per_node
N -m pirqa.train_dist`` trains (:func:`pirqa.train_dist.launch_argv`), and this process, the
Celery pool child that holds the job, follows rank 0's events:

- each replaced checkpoint file is copied to the object store at once (``last.pt`` of the
  version, as a single-process run writes it), so a re-delivered job resumes from it;
- each logged record reports progress, which is also where a cancelled job is noticed
  (:class:`pirqa.queue.task.JobAborted`): the run is then stopped, ranks and all;
- a :class:`~pirqa.errors.PirqaInputError` of a rank is raised here, as the same input error.

A resumed job copies the store's ``last.pt`` into the folder first: every rank starts from it.
``batch_size`` is per rank: N ranks train on N times the crops per step.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from pirqa.errors import PirqaInputError

STOP_GRACE_S = 10.0


def _stop(proc: subprocess.Popen) -> None:
    """Stop torchrun: SIGTERM (it stops its ranks), then SIGKILL the group; the ranks die
    with their launcher in any case (``pirqa.train_dist`` asks the kernel for that)."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=STOP_GRACE_S)


def _tail(path: Path, n: int = 20) -> str:
    lines = path.read_text(errors="replace").splitlines() if path.exists() else []
    return "\n".join(lines[-n:])


def train_with_torchrun(config: Any, images: list[tuple[str, Any, Any]], *, nproc: int,
                        checkpoints: Any, workdir: Path, bank: Any,
                        init_from: bytes | None = None,
                        log: Callable[[dict[str, Any]], None] | None = None,
                        map_location: Any = "cpu") -> Any:
    """Train like :func:`pirqa.train.train` (resuming from ``checkpoints``' ``last.pt``) on
    ``nproc`` processes; return a :class:`pirqa.train.TrainResult` with the generator loaded
    on ``map_location``."""
    import torch

    from pirqa.model import load_generator
    from pirqa.train import GENERATOR, LAST, DirectoryCheckpoints, TrainResult
    from pirqa.train_dist import (
        CHECKPOINTS,
        PARENT_ENV,
        launch_argv,
        parse_event,
        read_result,
        write_run,
    )

    # each rank picks its own GPU (cuda:LOCAL_RANK); a CPU run stays on the CPU
    device = "cpu" if str(config.device or "").startswith("cpu") else None
    if device is None and torch.cuda.device_count() < nproc:
        raise PirqaInputError(f"this trainer sees {torch.cuda.device_count()} GPUs, too few "
                              f"for {nproc} ranks; give it more GPUs (CUDA_VISIBLE_DEVICES) "
                              "or set PIRQA_TRAIN_PROCESSES lower",
                              source="PIRQA_TRAIN_PROCESSES")
    run = write_run(workdir / "torchrun", replace(config, device=device), images, bank=bank,
                    init_from=init_from)
    files = DirectoryCheckpoints(run / CHECKPOINTS)
    last = checkpoints.read(LAST)
    if last is not None:
        files.write(LAST, last)
    stderr = run / "torchrun.log"
    env = {**os.environ, PARENT_ENV: str(os.getpid())}
    with open(stderr, "ab") as err:
        proc = subprocess.Popen(launch_argv(run, nproc), stdout=subprocess.PIPE, stderr=err,
                                env=env, text=True, start_new_session=True)
    error: dict[str, Any] | None = None
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            event = parse_event(line.rstrip("\n"))
            if event is None:
                continue
            if "checkpoint" in event:
                name = str(event["checkpoint"])
                data = files.read(name)
                if data is not None:
                    checkpoints.write(name, data)
            elif "record" in event and log is not None:
                log(event["record"])
            elif "error" in event:
                error = event
        code = proc.wait()
    finally:
        _stop(proc)
    if error is not None:
        raise PirqaInputError(str(error["error"]), source=error.get("source"))
    if code != 0:
        raise RuntimeError(f"torchrun with {nproc} processes exited with {code}:\n"
                           f"{_tail(stderr)}")
    summary = read_result(run)
    for name in (LAST, GENERATOR):  # the final files, whatever was announced
        data = files.read(name)
        if data is not None:
            checkpoints.write(name, data)
    generator_bytes = files.read(GENERATOR)
    if generator_bytes is None:
        raise RuntimeError("the distributed run wrote no generator")
    return TrainResult(step=int(summary["step"]), history=list(summary["history"]),
                       resumed_from=summary["resumed_from"],
                       generator=load_generator(generator_bytes,
                                                map_location=map_location).eval())


__all__ = ["train_with_torchrun"]
