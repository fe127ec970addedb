"""What the trainer service decides, apart from the training loop itself.

The ``train`` job (:mod:`services.trainer.tasks`) and the beat entry that submits it share
these pieces, each small enough to test alone:

- the job's params are :class:`pirqa.params.TrainParams`, the model the API checked them with;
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
``train_shared_teams`` in :class:`pirqa.config.Settings`). The inference side uses a team's
own active version first, then the shared one.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from pirqa.config import Settings
from pirqa.errors import PirqaInputError

if TYPE_CHECKING:
    from pirqa.patchbank import PatchBank

MCOP_NAME = "mcop.npz"
BANK_CONTENT_TYPE = "application/x-pirqa-patchbank+npz"
CHECKPOINT_CONTENT_TYPE = "application/x-pirqa-checkpoint"


# ---------------------------------------------------------------------------------------------
# the jobs the beat submits


def scheduled_job_params(settings: Settings) -> dict[str, Any]:
    """Params of a job the beat submits (fine-tune from the active version), from the
    ``train_*`` settings (``PIRQA_TRAIN_*``)."""
    return {"method": settings.train_method, "steps": settings.train_steps,
            "batch_size": settings.train_batch_size, "crop_width": settings.train_crop_width,
            "generator": settings.train_generator, "init_from": "active"}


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
