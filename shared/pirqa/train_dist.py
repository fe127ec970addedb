"""A training run on several processes: ``torchrun --nproc_per_node N -m pirqa.train_dist``.

:func:`pirqa.train.train` already trains data-parallel when it runs under torchrun (each rank
draws its own crops and patch-bank shard, gradients are averaged after every backward, one GPU
per rank through ``torch.cuda.set_device(LOCAL_RANK)``, only rank 0 writes). This module is
what a service launches to get there, without sharing anything but files with the ranks:

1. :func:`write_run` puts a run's inputs in a folder: ``config.json`` (a
   :class:`~pirqa.train.TrainConfig`), ``images.npz`` (the training images), ``bank.npz`` (the
   patch bank) and ``init.pt`` (the generator to fine-tune, if any); ``ckpt/`` holds the
   checkpoints (put a ``last.pt`` there to resume).
2. :func:`launch_argv` is the command: ``python -m pirqa.train_dist launch --nproc N RUN``,
   which runs torchrun's launcher (``torch.distributed.run``, standalone rendezvous on a free
   port) in that process, after asking the kernel to kill it when its parent dies; torchrun
   starts ``python -m pirqa.train_dist rank RUN`` N times, and each rank asks the same.
   A killed service therefore never leaves ranks training behind.
3. Rank 0 tells the launching process what happens, one line per event on stdout, each
   ``PIRQA-DIST <json>``: ``{"record": {...}}`` (the losses every ``log_every`` steps),
   ``{"checkpoint": "last.pt"}`` (a checkpoint file was replaced: copy it where it must
   survive), ``{"error": ..., "source": ...}`` (a :class:`~pirqa.errors.PirqaInputError`);
   at the end it writes ``result.json`` (step reached, step resumed from, per-step losses).

Rank 0 is the only writer; every rank reads ``ckpt/last.pt`` to resume from the same step.
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import sys
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from pirqa.errors import PirqaInputError

EVENT_PREFIX = "PIRQA-DIST "
CONFIG, IMAGES, BANK, INIT, CHECKPOINTS, RESULT = (
    "config.json", "images.npz", "bank.npz", "init.pt", "ckpt", "result.json")
PARENT_ENV = "PIRQA_DIST_PARENT_PID"


def write_run(run_dir: str | os.PathLike, config: Any,
              images: Sequence[tuple[str, np.ndarray, np.ndarray]], *, bank: Any,
              init_from: bytes | None = None) -> Path:
    """Write a run's inputs into ``run_dir`` (created).

    Parameters
    ----------
    config : TrainConfig
    images : (id, channels (5, H, W), mask (H, W)) per training image.
    bank : PatchBank over ``images``.
    init_from : generator checkpoint bytes to fine-tune from.
    """
    run = Path(run_dir)
    (run / CHECKPOINTS).mkdir(parents=True, exist_ok=True)
    (run / CONFIG).write_text(json.dumps(asdict(config)))
    arrays: dict[str, Any] = {"ids": np.array([i for i, _, _ in images], dtype=str)}
    for k, (_, channels, mask) in enumerate(images):
        arrays[f"channels{k}"] = np.asarray(channels, dtype=np.float32)
        arrays[f"mask{k}"] = np.asarray(mask, dtype=bool)
    np.savez(run / IMAGES, **arrays)
    (run / BANK).write_bytes(bank.to_bytes())
    if init_from is not None:
        (run / INIT).write_bytes(init_from)
    return run


def launch_argv(run_dir: str | os.PathLike, nproc: int) -> list[str]:
    """The command that trains the run in ``run_dir`` on ``nproc`` processes."""
    if nproc < 1:
        raise PirqaInputError(f"a run needs at least one process, got {nproc}",
                              source="nproc")
    return [sys.executable, "-m", "pirqa.train_dist", "launch", "--nproc", str(nproc),
            str(run_dir)]


def parse_event(line: str) -> dict[str, Any] | None:
    """The event of one stdout line of a run, or None for any other line."""
    if not line.startswith(EVENT_PREFIX):
        return None
    try:
        event = json.loads(line[len(EVENT_PREFIX):])
    except ValueError:
        return None
    return event if isinstance(event, dict) else None


def read_result(run_dir: str | os.PathLike) -> dict[str, Any]:
    path = Path(run_dir) / RESULT
    if not path.exists():
        raise RuntimeError(f"the distributed run in {run_dir} ended without a result")
    return json.loads(path.read_text())


# ---------------------------------------------------------------------------------------------
# inside the launched processes


def _die_with_parent() -> None:
    """SIGKILL this process when its parent dies (Linux); exit now if it already has."""
    expected = os.environ.get(PARENT_ENV)
    if sys.platform.startswith("linux"):
        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0)
    if expected is not None and os.getppid() != int(expected):
        os._exit(1)  # the parent died before the request took effect


def _emit(event: dict[str, Any]) -> None:
    print(EVENT_PREFIX + json.dumps(event), flush=True)


class _AnnouncedCheckpoints:
    """Checkpoints in ``ckpt/``, each write announced to the launching process."""

    def __init__(self, path: Path) -> None:
        from pirqa.train import DirectoryCheckpoints

        self.files = DirectoryCheckpoints(path)

    def read(self, name: str) -> bytes | None:
        return self.files.read(name)

    def write(self, name: str, data: bytes) -> None:
        self.files.write(name, data)
        _emit({"checkpoint": name})


def _load_images(path: Path) -> list[tuple[str, np.ndarray, np.ndarray]]:
    with np.load(path) as z:
        ids = [str(i) for i in z["ids"]]
        return [(i, z[f"channels{k}"], z[f"mask{k}"]) for k, i in enumerate(ids)]


def _rank(run: Path) -> int:
    from pirqa.patchbank import PatchBank
    from pirqa.train import TrainConfig, train

    rank = int(os.environ.get("RANK", "0"))
    try:
        config = TrainConfig.from_dict(json.loads((run / CONFIG).read_text()))
        init = (run / INIT).read_bytes() if (run / INIT).exists() else None
        result = train(config, _load_images(run / IMAGES),
                       checkpoint_io=_AnnouncedCheckpoints(run / CHECKPOINTS), resume=True,
                       log=lambda record: _emit({"record": record}),
                       bank=PatchBank.from_bytes((run / BANK).read_bytes()), init_from=init)
    except PirqaInputError as exc:
        if rank == 0:
            _emit({"error": exc.message, "source": exc.source})
        return 2
    if rank == 0:
        tmp = run / f".{RESULT}.tmp"
        tmp.write_text(json.dumps({"step": result.step, "resumed_from": result.resumed_from,
                                   "history": result.history,
                                   "world_size": int(os.environ.get("WORLD_SIZE", "1"))}))
        os.replace(tmp, run / RESULT)
    return 0


def _launch(run: Path, nproc: int) -> int:
    from torch.distributed import run as torchrun

    os.environ[PARENT_ENV] = str(os.getpid())  # the ranks' parent is this process
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        torchrun.main(["--standalone", "--nproc_per_node", str(nproc), "--module",
                       "pirqa.train_dist", "rank", str(run)])
    except Exception as exc:  # noqa: BLE001 - torchrun raises ChildFailedError; the ranks said why
        print(f"pirqa.train_dist: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    _die_with_parent()
    if len(args) == 2 and args[0] == "rank":
        return _rank(Path(args[1]))
    if len(args) == 4 and args[0] == "launch" and args[1] == "--nproc":
        return _launch(Path(args[3]), int(args[2]))
    print("usage: python -m pirqa.train_dist launch --nproc N RUN_DIR | rank RUN_DIR",
          file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["EVENT_PREFIX", "launch_argv", "main", "parse_event", "read_result", "write_run"]
