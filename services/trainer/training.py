"""What the trainer service decides, apart from the training loop itself.

The ``train`` job (:mod:`services.trainer.tasks`) and the beat entry that submits it share
these pieces, each small enough to test alone:

- :class:`TrainParams`: the job's params, validated (a bad one is named in the job's error);
- the **data manifest**: the team's MCOP images are the ``mcop.npz`` artifacts of its
  succeeded ``project`` jobs, the newest per structure. An image's id is the projection job's
  id (a re-projection is a new image), its checksum the artifact's sha256. The manifest's
  digest names the data, and the beat's Idempotency-Key is made from it
  (:func:`idempotency_key`), so two beats that see the same data submit one job;
- the **held-out split** (:func:`split_columns`): the last ``held_out`` fraction of each
  image's columns is never trained on; evaluation draws its windows and synthetic masks there;
- the **patch bank** in the object store (:func:`update_bank`): only images it does not hold
  yet are scanned;
- :class:`StoreCheckpoints`: the :class:`pirqa.train.CheckpointIO` of the object store, so a
  re-delivered job resumes from its last checkpoint;
- promotion is not decided here: the gate (:mod:`pirqa.evaluation.gate`) judges every
  candidate against the active version, the shipped model and OpenCV Telea, and
  :mod:`pirqa.versions` applies its decision.

Scopes. A version belongs to a team (``team_id``), or to the institution (``team_id`` NULL)
when it is trained with ``scope: shared`` on the images of the teams listed in
``PIRQA_TRAIN_SHARED_TEAMS`` (the opt-in: a comma-separated list of team ids; see
:class:`TrainerSettings`). The inference side uses a team's own active version first, then the
shared one (:func:`services.inferencer.completion.choose_model`).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from pirqa.errors import PirqaInputError

if TYPE_CHECKING:  # pirqa.patchbank imports torch: only the training child loads it
    from pirqa.patchbank import PatchBank

MCOP_NAME = "mcop.npz"
BANK_CONTENT_TYPE = "application/x-pirqa-patchbank+npz"
CHECKPOINT_CONTENT_TYPE = "application/x-pirqa-checkpoint"
SCOPES = ("team", "shared")


# ---------------------------------------------------------------------------------------------
# settings of the service (PIRQA_TRAIN_*), read once per process


@dataclass(frozen=True)
class TrainerSettings:
    """The trainer's own knobs, from ``PIRQA_TRAIN_*`` environment variables.

    ``min_new_structures``: the beat submits a fine-tuning job for a scope once this many of
    its structures have a projection the scope's last model was not trained on.
    ``shared_teams``: team ids opted in to the institution-wide model (empty: none).
    ``steps``, ``batch_size``, ``crop_width``, ``generator``, ``method``: the params of the jobs
    the beat submits. ``device``: where the trainer trains and evaluates (``cpu``, ``cuda``,
    ``cuda:N``; empty: the first visible GPU, else the CPU).
    """

    min_new_structures: int = 20
    shared_teams: tuple[str, ...] = ()
    steps: int = 2000
    batch_size: int = 4
    crop_width: int = 256
    generator: str = "tiny"
    method: str = "ours"
    device: str = ""  # cpu, cuda, cuda:N; empty: the first visible GPU, else the CPU

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> TrainerSettings:
        env = os.environ if env is None else env

        def integer(name: str, default: int) -> int:
            raw = env.get(f"PIRQA_TRAIN_{name.upper()}", "").strip()
            if not raw:
                return default
            try:
                value = int(raw)
            except ValueError:
                raise PirqaInputError(f"expected a whole number, got {raw!r}",
                                      source=f"PIRQA_TRAIN_{name.upper()}") from None
            if value < 1:
                raise PirqaInputError(f"must be positive, got {value}",
                                      source=f"PIRQA_TRAIN_{name.upper()}")
            return value

        teams = tuple(t.strip() for t in env.get("PIRQA_TRAIN_SHARED_TEAMS", "").split(",")
                      if t.strip())
        device = env.get("PIRQA_TRAIN_DEVICE", "").strip()
        if device and not re.fullmatch(r"cpu|cuda(:\d+)?", device):
            raise PirqaInputError(f"expected cpu, cuda or cuda:N, got {device!r}",
                                  source="PIRQA_TRAIN_DEVICE")
        return cls(min_new_structures=integer("min_new_structures", cls.min_new_structures),
                   shared_teams=teams, steps=integer("steps", cls.steps),
                   batch_size=integer("batch_size", cls.batch_size),
                   crop_width=integer("crop_width", cls.crop_width),
                   generator=env.get("PIRQA_TRAIN_GENERATOR", "").strip() or cls.generator,
                   method=env.get("PIRQA_TRAIN_METHOD", "").strip() or cls.method,
                   device=device)

    def job_params(self) -> dict[str, Any]:
        """Params of a job the beat submits (fine-tune from the active version)."""
        return {"method": self.method, "steps": self.steps, "batch_size": self.batch_size,
                "crop_width": self.crop_width, "generator": self.generator,
                "init_from": "active"}


# ---------------------------------------------------------------------------------------------
# job params


@dataclass(frozen=True)
class TrainParams:
    """A ``train`` job's params. ``None`` means: the method's (or the parent's) choice."""

    method: str = "ours"
    steps: int = 2000
    crop_width: int = 256
    batch_size: int = 4
    seed: int = 0
    generator: str | None = None  # None: the parent's configuration, else tiny
    discriminator: str | None = None  # projected | patch
    disc_ndf: int | None = None  # discriminator width (None: the default 64)
    use_sim: bool | None = None
    use_reg: bool | None = None
    checkpoint_every: int | None = None  # None: about 20 checkpoints per run
    held_out: float = 0.25  # fraction of each image's columns kept for evaluation
    eval_windows: int = 16
    init_from: str = "active"  # active | none | a model version id
    scope: str = "team"  # team | shared
    data: tuple[str, ...] | None = None  # projection job ids; None: all current images

    @property
    def checkpoint_interval(self) -> int:
        return self.checkpoint_every or max(1, self.steps // 20)


_INT_PARAMS = {"steps": (1, 1_000_000), "crop_width": (16, 1 << 16), "batch_size": (1, 256),
               "seed": (0, 2 ** 31 - 1), "checkpoint_every": (1, 1_000_000),
               "eval_windows": (1, 1024), "disc_ndf": (4, 512)}


def train_params(params: Mapping[str, Any]) -> TrainParams:
    """Validate a ``train`` job's params; raise PirqaInputError naming the bad one."""
    from pirqa.model import GENERATOR_CONFIGS
    from pirqa.train import METHODS

    names = list(TrainParams.__dataclass_fields__)
    unknown = sorted(set(params) - set(names))
    if unknown:
        raise PirqaInputError(f"unknown parameter(s) {', '.join(unknown)} for a training; "
                              f"use {', '.join(names)}", source="params")
    out: dict[str, Any] = {}
    for name, (lo, hi) in _INT_PARAMS.items():
        if params.get(name) is None:
            continue
        value = params[name]
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise PirqaInputError(f"must be a whole number between {lo} and {hi}, got "
                                  f"{value!r}", source=f"params.{name}")
        out[name] = value
    choices = {"method": tuple(METHODS), "generator": tuple(GENERATOR_CONFIGS),
               "discriminator": ("projected", "patch"), "scope": SCOPES}
    for name, allowed in choices.items():
        if params.get(name) is None:
            continue
        if params[name] not in allowed:
            raise PirqaInputError(f"must be one of {', '.join(allowed)}, got {params[name]!r}",
                                  source=f"params.{name}")
        out[name] = params[name]
    for name in ("use_sim", "use_reg"):
        if params.get(name) is not None:
            if not isinstance(params[name], bool):
                raise PirqaInputError("must be true or false", source=f"params.{name}")
            out[name] = params[name]
    if params.get("held_out") is not None:
        value = params["held_out"]
        if isinstance(value, bool) or not isinstance(value, int | float) \
                or not math.isfinite(value) or not 0.05 <= value <= 0.5:
            raise PirqaInputError(f"must be a fraction between 0.05 and 0.5, got {value!r}",
                                  source="params.held_out")
        out["held_out"] = float(value)
    if params.get("init_from") is not None:
        if not isinstance(params["init_from"], str) or not params["init_from"]:
            raise PirqaInputError("must be 'active', 'none' or a model version id",
                                  source="params.init_from")
        out["init_from"] = params["init_from"]
    if params.get("data") is not None:
        data = params["data"]
        if not isinstance(data, list) or not data \
                or not all(isinstance(i, str) and i for i in data):
            raise PirqaInputError("must be a non-empty list of projection job ids",
                                  source="params.data")
        out["data"] = tuple(data)
    return TrainParams(**out)


# ---------------------------------------------------------------------------------------------
# the data manifest and the idempotency key


@dataclass(frozen=True)
class ImageSource:
    """One training image: the ``mcop.npz`` of a succeeded projection job."""

    id: str  # the projection job's id
    team_id: str
    structure_id: str
    key: str
    sha256: str

    def as_dict(self) -> dict[str, str]:
        return asdict(self)


def latest_images(rows: Iterable[Any]) -> list[ImageSource]:
    """The newest projection per structure from rows of (job id, team id, structure id,
    finished_at, object key, sha256), sorted by image id."""
    newest: dict[str, tuple[Any, ImageSource]] = {}
    for job_id, team_id, structure_id, finished_at, key, sha256 in rows:
        if structure_id is None:
            continue
        seen = newest.get(structure_id)
        if seen is None or (finished_at, job_id) > (seen[0], seen[1].id):
            newest[structure_id] = (finished_at, ImageSource(job_id, team_id, structure_id, key,
                                                             sha256 or ""))
    return sorted((s for _, s in newest.values()), key=lambda s: s.id)


def manifest_digest(images: Sequence[ImageSource] | Sequence[Mapping[str, Any]]) -> str:
    """sha256 over the sorted (image id, checksum) pairs: the name of a training set."""
    pairs = sorted((i.id, i.sha256) if isinstance(i, ImageSource) else (i["id"], i["sha256"])
                   for i in images)
    return hashlib.sha256(json.dumps(pairs, separators=(",", ":")).encode()).hexdigest()


def idempotency_key(scope: str, images: Sequence[ImageSource]) -> str:
    """The Idempotency-Key of a scheduled training on ``images`` (one job per data set)."""
    return f"train:{scope}:{manifest_digest(images)[:48]}"


def new_structures(images: Sequence[ImageSource], last_manifest: Mapping[str, Any] | None
                   ) -> list[ImageSource]:
    """The images whose projection the last model (its manifest) was not trained on."""
    trained = {i["id"] for i in (last_manifest or {}).get("images", [])}
    return [i for i in images if i.id not in trained]


# ---------------------------------------------------------------------------------------------
# held-out split, patch bank


def split_columns(channels: np.ndarray, mask: np.ndarray, held_out: float
                  ) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Split an image (channels (5, H, W), mask (H, W)) into a training part, the first
    ``1 - held_out`` of its columns, and the held-out rest."""
    width = mask.shape[1]
    cut = int(round(width * (1.0 - held_out)))
    if not 0 < cut < width:
        raise PirqaInputError(f"an image {width} columns wide cannot be split for held-out "
                              "evaluation", source="images")
    return ((channels[:, :, :cut], mask[:, :cut]), (channels[:, :, cut:], mask[:, cut:]))


def bank_key(prefix: str, *, height: int, window: int, min_known: float, held_out: float
             ) -> str:
    """Object key of the patch bank of one scope, image height and split."""
    return (f"{prefix}trainer/patchbank-h{height}-w{window}-k{round(min_known * 100)}"
            f"-ho{round(held_out * 100)}.npz")


def update_bank(stored: bytes | None, items: Sequence[tuple[str, np.ndarray, np.ndarray]], *,
                window: int, min_known: float) -> tuple[PatchBank, list[str], bool]:
    """The patch bank of ``items`` ((id, channels, mask)), grown from the ``stored`` one.

    Only images the stored bank does not hold are scanned. A stored bank with another window,
    or holding an image that is no longer in the data (a deleted structure, a re-projection),
    is rebuilt from scratch.

    Returns
    -------
    bank, scanned ids, rebuilt
    """
    from pirqa.patchbank import PatchBank

    ids = {i for i, _, _ in items}
    bank: PatchBank | None = None
    if stored is not None:
        try:
            bank = PatchBank.from_bytes(stored)
        except PirqaInputError:
            bank = None
    rebuilt = bank is None or bank.window != window or bank.min_known != min_known \
        or bool(set(bank.image_ids) - ids)
    if rebuilt:
        bank = PatchBank(window=window, min_known=min_known)
    assert bank is not None
    held = set(bank.image_ids)
    scanned = [i for i, _, _ in items if i not in held]
    bank.add_images([it for it in items if it[0] not in held])
    return bank, scanned, rebuilt


# ---------------------------------------------------------------------------------------------
# checkpoints in the object store


class StoreCheckpoints:
    """:class:`pirqa.train.CheckpointIO` on the object store: ``<prefix><name>``.

    An S3 PUT replaces the object whole, so a kill never leaves half a checkpoint.
    """

    def __init__(self, store: Any, prefix: str) -> None:
        self.store = store
        self.prefix = prefix
        self.written: list[str] = []

    def key(self, name: str) -> str:
        return f"{self.prefix}{name}"

    def read(self, name: str) -> bytes | None:
        from pirqa.storage import ObjectNotFoundError

        try:
            return self.store.get_bytes(self.key(name))
        except ObjectNotFoundError:
            return None

    def write(self, name: str, data: bytes) -> None:
        self.store.put_bytes(self.key(name), data, content_type=CHECKPOINT_CONTENT_TYPE)
        self.written.append(name)
