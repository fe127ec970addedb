"""The trainer's torchrun launcher: real DDP on the CPU (gloo, 2 ranks), no servers.

:func:`services.trainer.distributed.train_with_torchrun` writes the run, starts ``python -m
pirqa.train_dist launch`` (torchrun's launcher in-process, standalone rendezvous), follows rank
0's events, copies each checkpoint to the object store (a local one here) and resumes from the
store's ``last.pt``. That two ranks really trained together is shown by the losses: step 1 is
computed before any update, so rank 0's reconstruction loss there is the single-process one;
step 2 follows an update with the gradients averaged over both ranks' draws, so it is not.
"""

from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from wall_arrays import wall_image

from pirqa.config import Settings
from pirqa.errors import PirqaInputError
from pirqa.model import load_generator
from pirqa.patchbank import PatchBank
from pirqa.storage import LocalStore
from pirqa.train import GENERATOR, LAST, TrainConfig, read_checkpoint, train
from services.trainer.distributed import train_with_torchrun
from services.trainer.training import StoreCheckpoints

# the from-scratch discriminator and no L_sim: nothing pretrained to load in each rank
CONFIG = TrainConfig(window=16, crop_width=64, batch_size=2, max_steps=2, log_every=1,
                     checkpoint_every=1, discriminator="patch", use_sim=False, disc_ndf=16,
                     device="cpu")


@pytest.fixture(scope="module")
def walls():
    return [(f"wall{i}", *wall_image(32, 140 + 20 * i, seed=i)) for i in range(3)]


@pytest.fixture(scope="module")
def bank(walls):
    return PatchBank.build(walls, window=16, min_known=CONFIG.min_known)


def _checkpoints(tmp_path: Path) -> StoreCheckpoints:
    return StoreCheckpoints(LocalStore(tmp_path / "store", secret_key="k"), "teams/t/models/v/")


def _ranks_of(run_dir: Path) -> list[int]:
    """Pids of processes still running with ``run_dir`` on their command line."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if str(run_dir) in cmdline:
            pids.append(int(entry.name))
    return pids


def test_two_gloo_ranks_train_together_checkpoint_and_resume(walls, bank, tmp_path) -> None:
    torch.set_num_threads(1)
    checkpoints = _checkpoints(tmp_path)
    records: list[dict] = []
    result = train_with_torchrun(CONFIG, walls, nproc=2, checkpoints=checkpoints,
                                 workdir=tmp_path / "attempt1", bank=bank, log=records.append)
    assert result.step == 2 and result.resumed_from is None and len(result.history) == 2
    assert [r["world_size"] for r in records] == [2, 2]  # rank 0's records, 2 ranks joined
    single = train(CONFIG, walls, bank=bank).history
    # the reconstruction term of rank 0's crops (the bank's real windows are sharded by rank)
    assert result.history[0]["cons"] == single[0]["cons"]  # before any update: the same
    assert result.history[1]["cons"] != single[1]["cons"]  # after one, averaged over 2 ranks
    # rank 0 wrote each checkpoint, and each was copied to the store when announced
    assert checkpoints.written.count(LAST) >= 2
    saved = read_checkpoint(checkpoints.read(LAST))
    assert saved["world_size"] == 2 and saved["step"] == 2
    stored = load_generator(checkpoints.read(GENERATOR)).state_dict()
    for name, value in result.generator.state_dict().items():
        torch.testing.assert_close(value, stored[name], msg=name)

    # a re-delivered job: a new attempt folder, the store's last.pt; on to step 4
    more = train_with_torchrun(replace(CONFIG, max_steps=4), walls, nproc=2,
                               checkpoints=checkpoints, workdir=tmp_path / "attempt2",
                               bank=bank)
    assert more.resumed_from == 2 and more.step == 4 and len(more.history) == 2
    assert read_checkpoint(checkpoints.read(LAST))["step"] == 4
    assert not _ranks_of(tmp_path)


class Cancelled(Exception):
    pass


def test_a_cancelled_run_stops_every_rank(walls, bank, tmp_path) -> None:
    def cancel(record: dict) -> None:  # what JobContext.progress does for a cancelled job
        raise Cancelled

    with pytest.raises(Cancelled):
        train_with_torchrun(replace(CONFIG, max_steps=10_000), walls, nproc=2,
                            checkpoints=_checkpoints(tmp_path), workdir=tmp_path / "attempt",
                            bank=bank, log=cancel)
    deadline = time.monotonic() + 15
    while _ranks_of(tmp_path) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _ranks_of(tmp_path)


PARENT = """
import sys
from dataclasses import replace
sys.path.insert(0, {tests!r})
from test_train_dist import CONFIG, _checkpoints
from wall_arrays import wall_image
from pathlib import Path
from pirqa.patchbank import PatchBank
from services.trainer.distributed import train_with_torchrun
walls = [(f"wall{{i}}", *wall_image(32, 140 + 20 * i, seed=i)) for i in range(3)]
bank = PatchBank.build(walls, window=16, min_known=CONFIG.min_known)
root = Path({root!r})
train_with_torchrun(replace(CONFIG, max_steps=10_000), walls, nproc=2,
                    checkpoints=_checkpoints(root), workdir=root / "attempt", bank=bank)
"""


def test_ranks_die_with_the_process_that_launched_them(tmp_path) -> None:
    """A kill -9 of the Celery pool child that holds the job leaves no rank training."""
    import ctypes
    import signal
    import subprocess
    import sys

    def die_with_pytest() -> None:  # a killed pytest must not leave this run training
        ctypes.CDLL(None).prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG

    code = PARENT.format(tests=str(Path(__file__).parent), root=str(tmp_path))
    parent = subprocess.Popen([sys.executable, "-c", code], env=os.environ.copy(),
                              preexec_fn=die_with_pytest)
    try:
        deadline = time.monotonic() + 120
        store = _checkpoints(tmp_path)
        while store.read(LAST) is None:  # the ranks are training
            assert parent.poll() is None and time.monotonic() < deadline
            time.sleep(0.2)
        assert len(_ranks_of(tmp_path)) >= 3  # the launcher and its two ranks
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    deadline = time.monotonic() + 15
    while _ranks_of(tmp_path) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _ranks_of(tmp_path)


def test_a_ranks_input_error_is_the_jobs_input_error(walls, bank, tmp_path) -> None:
    with pytest.raises(PirqaInputError) as err:  # a window taller than the 32-row images
        train_with_torchrun(replace(CONFIG, window=48), walls, nproc=2,
                            checkpoints=_checkpoints(tmp_path), workdir=tmp_path / "attempt",
                            bank=bank)
    assert err.value.source == "window" and "does not fit" in err.value.message


def test_processes_setting() -> None:
    assert Settings.from_env({}).train_processes == 1
    assert Settings.from_env({"PIRQA_TRAIN_PROCESSES": "4",
                              "PIRQA_TRAIN_DEVICE": "cuda"}).train_processes == 4
    with pytest.raises(PirqaInputError) as err:
        Settings.from_env({"PIRQA_TRAIN_PROCESSES": "0"})
    assert err.value.source == "PIRQA_TRAIN_PROCESSES"
    with pytest.raises(PirqaInputError) as err:  # each rank takes cuda:LOCAL_RANK
        Settings.from_env({"PIRQA_TRAIN_PROCESSES": "2", "PIRQA_TRAIN_DEVICE": "cuda:1"})
    assert err.value.source == "PIRQA_TRAIN_DEVICE"
