"""The trainer service's decisions: params, manifest and idempotency key, training window,
incremental patch bank, held-out split, and resuming from checkpoints in an object store."""

from __future__ import annotations

from dataclasses import replace
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
import torch
from wall_arrays import wall_image

from pirqa.config import Settings
from pirqa.errors import PirqaInputError
from pirqa.params import parse_params
from pirqa.patchbank import PatchBank
from pirqa.storage import LocalStore
from pirqa.train import LAST, TrainConfig, read_checkpoint, train
from services.trainer.training import (
    ImageSource,
    StoreCheckpoints,
    bank_key,
    idempotency_key,
    latest_images,
    manifest_digest,
    new_structures,
    scheduled_job_params,
    split_columns,
    update_bank,
)


def train_params(params: dict):
    """What the training worker reads: the job's params through the one model of its kind."""
    return parse_params("train", params)


def _img(i: str, sha: str = "", structure: str | None = None) -> ImageSource:
    return ImageSource(id=i, team_id="t", structure_id=structure or f"s-{i}", key=f"k/{i}",
                       sha256=sha or f"sha-{i}")


# ------------------------------------------------------------------------------- params


def test_params_defaults_and_values() -> None:
    p = train_params({})
    assert (p.method, p.steps, p.init_from, p.scope, p.data) == ("ours_cpu", 2000, "active",
                                                                  "team", None)
    assert p.checkpoint_interval == 100  # about 20 checkpoints a run
    p = train_params({"steps": 7, "discriminator": "patch", "use_sim": False,
                      "generator": "tiny", "data": ["a", "b"], "held_out": 0.3})
    assert (p.steps, p.discriminator, p.use_sim, p.generator, p.data, p.held_out) == (
        7, "patch", False, "tiny", ["a", "b"], 0.3)
    assert p.checkpoint_interval == 1


@pytest.mark.parametrize(("params", "source"), [
    ({"steps": 0}, "params.steps"), ({"steps": True}, "params.steps"),
    ({"steps": 2.5}, "params.steps"), ({"method": "gan"}, "params.method"),
    ({"generator": "huge"}, "params.generator"), ({"use_sim": "no"}, "params.use_sim"),
    ({"held_out": 0.9}, "params.held_out"), ({"held_out": float("nan")}, "params.held_out"),
    ({"data": []}, "params.data"), ({"data": "job"}, "params.data"),
    ({"scope": "world"}, "params.scope"), ({"learning_rate": 1}, "params.learning_rate"),
    ({"steps": "7"}, "params.steps"), ({"data": ["a", ""]}, "params.data.1"),
    ({"init_from": "shipped", "generator": "base"}, "params.init_from"),
])
def test_bad_params_are_named(params: dict, source: str) -> None:
    with pytest.raises(PirqaInputError) as err:
        train_params(params)
    assert err.value.source == source


def test_trainer_settings_from_env() -> None:
    s = Settings.from_env({"PIRQA_TRAIN_MIN_NEW_STRUCTURES": "3",
                           "PIRQA_TRAIN_SHARED_TEAMS": " a, b ,,", "PIRQA_TRAIN_STEPS": "9",
                           "PIRQA_TRAIN_DEVICE": " cuda:1 "})
    assert (s.train_min_new_structures, s.train_shared_teams, s.train_steps,
            s.train_device) == (3, ("a", "b"), 9, "cuda:1")
    params = scheduled_job_params(s)
    assert params["init_from"] == "active" and params["steps"] == 9
    assert parse_params("train", params).steps == 9  # the beat's jobs pass the job contract
    assert Settings.from_env({}).train_min_new_structures == 20
    with pytest.raises(PirqaInputError) as err:
        Settings.from_env({"PIRQA_TRAIN_MIN_NEW_STRUCTURES": "0"})
    assert err.value.source == "PIRQA_TRAIN_MIN_NEW_STRUCTURES"
    with pytest.raises(PirqaInputError) as err:
        Settings.from_env({"PIRQA_TRAIN_DEVICE": "gpu"})
    assert err.value.source == "PIRQA_TRAIN_DEVICE"


def test_the_params_lists_match_the_trainer_and_the_model() -> None:
    from pirqa.model import GENERATOR_CONFIGS
    from pirqa.params import GENERATORS, TRAIN_METHODS
    from pirqa.train import METHODS

    assert TRAIN_METHODS == tuple(METHODS) and GENERATORS == tuple(GENERATOR_CONFIGS)


# ----------------------------------------------------------------- manifest, idempotency


def test_manifest_digest_names_the_data_set() -> None:
    a, b = _img("a"), _img("b")
    assert manifest_digest([a, b]) == manifest_digest([b, a])  # order does not matter
    assert manifest_digest([a, b]) == manifest_digest([a.as_dict(), b.as_dict()])
    assert manifest_digest([a, b]) != manifest_digest([a])
    assert manifest_digest([a, b]) != manifest_digest([a, replace(b, sha256="other")])
    key = idempotency_key("team", [a, b])
    assert key == idempotency_key("team", [b, a]) and key.startswith("train:team:")
    assert key != idempotency_key("shared", [a, b]) and len(key) <= 255
    assert key != idempotency_key("team", [a, b, _img("c")])


def test_latest_projection_per_structure_is_the_image() -> None:
    t0 = datetime(2024, 1, 1, tzinfo=UTC)
    rows = [("j1", "t", "s1", t0, "k1", "h1"), ("j2", "t", "s1", t0 + timedelta(hours=1), "k2",
                                                 "h2"),
            ("j3", "t", "s2", t0, "k3", "h3"), ("j4", "t", None, t0, "k4", "h4")]
    images = latest_images(rows)
    assert [(i.id, i.structure_id, i.key) for i in images] == [("j2", "s1", "k2"),
                                                               ("j3", "s2", "k3")]
    # the last model saw j1 (s1's old projection) and j3: s1 was re-projected, so one is new
    last = {"images": [_img("j1").as_dict(), _img("j3").as_dict()]}
    assert [i.id for i in new_structures(images, last)] == ["j2"]
    assert len(new_structures(images, None)) == 2


# ---------------------------------------------------------------------- training window


def test_train_window_fits_the_image_so_384_rows_train() -> None:
    from services.trainer.tasks import train_window

    # a 384-row projection of a wall known only up to about 80 rows: no 96x96 window is
    # almost complete, the "cannot be trained at all"
    ch, mask = wall_image(384, 400, seed=5, known_top=0.2)
    items = [("a", ch, mask)]
    assert train_window(items, 384, None, min_known=0.95) == 48
    ch, mask = wall_image(384, 400, seed=5, known_top=0.7)
    assert train_window([("a", ch, mask)], 384, None, min_known=0.95) == 96  # the paper's
    with pytest.raises(PirqaInputError, match="no 96x96 window"):
        train_window(items, 384, 96, min_known=0.95)  # a window asked for is not changed


# --------------------------------------------------------------------- bank and split


@pytest.fixture(scope="module")
def walls() -> list[tuple[str, np.ndarray, np.ndarray]]:
    return [(f"w{i}", *wall_image(32, 120 + 16 * i, seed=i)) for i in range(3)]


def _windows(bank: PatchBank) -> set[tuple[str, int, int]]:
    return {(bank.image_ids[k], int(y), int(x))
            for k, y, x in zip(bank.image_index, bank.ys, bank.xs, strict=True)}


def test_bank_grows_incrementally(walls) -> None:
    first, scanned, rebuilt = update_bank(None, walls[:2], window=8, min_known=0.95)
    assert scanned == ["w0", "w1"] and rebuilt and len(first) > 0
    stored = first.to_bytes()
    grown, scanned, rebuilt = update_bank(stored, walls, window=8, min_known=0.95)
    assert scanned == ["w2"] and not rebuilt  # only the new image was scanned
    fresh = PatchBank.build(walls, window=8, min_known=0.95)
    assert _windows(grown) == _windows(fresh) and len(grown) > len(first)
    # nothing new: nothing scanned
    _, scanned, rebuilt = update_bank(grown.to_bytes(), walls, window=8, min_known=0.95)
    assert scanned == [] and not rebuilt
    # an image gone from the data (structure deleted), or another window: rebuilt
    smaller, scanned, rebuilt = update_bank(grown.to_bytes(), walls[1:], window=8,
                                            min_known=0.95)
    assert rebuilt and scanned == ["w1", "w2"] and "w0" not in smaller.image_ids
    _, scanned, rebuilt = update_bank(stored, walls[:2], window=4, min_known=0.95)
    assert rebuilt and scanned == ["w0", "w1"]
    # a corrupt stored bank is rebuilt rather than failing the training
    _, _, rebuilt = update_bank(b"not a bank", walls[:1], window=8, min_known=0.95)
    assert rebuilt
    assert bank_key("teams/t/", height=256, window=64, min_known=0.95, held_out=0.25) == \
        "teams/t/trainer/patchbank-h256-w64-k95-ho25.npz"


def test_held_out_split_keeps_columns_apart(walls) -> None:
    _, channels, mask = walls[0]
    (tc, tm), (ec, em) = split_columns(channels, mask, 0.25)
    assert tc.shape == (5, 32, 90) and ec.shape == (5, 32, 30)
    assert np.array_equal(np.concatenate([tm, em], axis=1), mask)
    assert np.array_equal(np.concatenate([tc, ec], axis=2), channels)
    with pytest.raises(PirqaInputError):
        split_columns(channels[:, :, :1], mask[:, :1], 0.25)


# ---------------------------------------------------------------- checkpoints in a store


def test_training_resumes_from_the_object_store(walls, tmp_path) -> None:
    torch.set_num_threads(1)
    store = LocalStore(tmp_path / "objects", secret_key="k")
    config = TrainConfig(window=8, crop_width=48, batch_size=2, max_steps=4, log_every=1,
                         checkpoint_every=2, discriminator="patch", use_sim=False, disc_ndf=8)
    ckpt = StoreCheckpoints(store, "teams/t/models/v1/")
    assert ckpt.read(LAST) is None
    whole = train(config, walls, checkpoint_io=StoreCheckpoints(store, "teams/t/models/v0/"))
    first = train(replace(config, max_steps=2), walls, checkpoint_io=ckpt)  # killed at step 2
    assert first.step == 2 and store.exists("teams/t/models/v1/last.pt")
    assert read_checkpoint(ckpt.read(LAST))["step"] == 2
    again = train(config, walls, checkpoint_io=ckpt)  # the re-delivered job
    assert again.resumed_from == 2 and [h["step"] for h in again.history] == [3, 4]
    assert again.history == whole.history[2:]  # as if never interrupted
    assert read_checkpoint(ckpt.read(LAST))["step"] == 4


# ------------------------------------------------------------------ init_from checkpoints


def test_an_unreadable_init_from_checkpoint_is_an_input_error(tmp_path) -> None:
    from types import SimpleNamespace

    from pirqa.model import GENERATOR_CONFIGS, Generator, save_generator
    from pirqa.versions import sha256_bytes
    from services.trainer.tasks import _read_model

    store = LocalStore(tmp_path / "objects", secret_key="k")
    ctx = SimpleNamespace(store=store)
    good = save_generator(Generator(GENERATOR_CONFIGS["tiny"]))
    store.put_bytes("m/good.pt", good)
    data, generator = _read_model(ctx, "m/good.pt", sha256=sha256_bytes(good),
                                  source="params.init_from")
    assert data == good and generator is not None
    with pytest.raises(PirqaInputError, match="no longer in the object store") as err:
        _read_model(ctx, "m/gone.pt", sha256=None, source="params.init_from")
    assert err.value.source == "params.init_from"
    flipped = bytearray(good)
    flipped[len(flipped) // 2] ^= 0xFF  # torch would load this: only the checksum tells
    store.put_bytes("m/flipped.pt", bytes(flipped))
    with pytest.raises(PirqaInputError, match="checksum mismatch"):
        _read_model(ctx, "m/flipped.pt", sha256=sha256_bytes(good), source="params.init_from")
    for n, bad in enumerate((good[: len(good) // 2], b"not a checkpoint at all")):
        store.put_bytes(f"m/bad{n}.pt", bad)
        with pytest.raises(PirqaInputError, match="corrupt") as err:
            _read_model(ctx, f"m/bad{n}.pt", sha256=None, source="params.init_from")
        assert err.value.source == "params.init_from" and "init_from 'none'" in err.value.message
