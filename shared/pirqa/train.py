"""Self-supervised training of the MCOP completer (paper §3.2), readable top to bottom.

``train(config, images, out_dir=...)``: setup, schedule, loop, eval, checkpoint. There is no
ground truth: the generator ``C`` completes crops of the training images, and

- ``L_adv``: an observation of the completion must fool the discriminator;
- ``L_cons``: known pixels must be reproduced (also those hidden from ``C`` by the synthetic
  holes below, which is where the reproduction is not trivial);
- ``L_reg``: every column of the output's rotation channel must turn by pi in total;
- ``L_sim``: adjacent windows of the output must share their texture (Gram matrices of VGG19
  features), for consistency beyond the window the discriminator sees.

One trainer, many methods (``TrainConfig.for_method``)
------------------------------------------------------
====================  =======================================================================
``ours``              observation ``patch``: random ``w x w`` windows of the completion
                      against windows of the patch bank ``D_w``; projected discriminator;
                      ``L_sim`` and ``L_reg`` on.
``uair``              MCOP+UAIR: observation ``mask``: the whole completed crop re-masked with
                      a mask drawn from another training crop, against real masked crops.
``ssii_patch``        MCOP+SSII(Patch): observation ``patch`` without ``L_sim``, with the
                      from-scratch spectral-norm PatchGAN instead of the projected one.
``ours_no_sim``       the ablation without ``L_sim``.
``ours_no_reg``       the ablation without ``L_reg``.
====================  =======================================================================

Choices the paper leaves open (all in :class:`TrainConfig`)
-----------------------------------------------------------
- ``C`` trains on full-height crops of ``crop_width`` columns (images are up to 9353 wide).
- ``holes``: a fraction of each crop's *known* pixels is hidden from ``C`` (random boxes) and
  ``L_cons`` scores their reproduction. The paper only applies ``L_cons`` to pixels ``C`` can
  see; hiding some gives the consistency term something to learn. ``holes=0`` is the paper.
- Fake windows are zeroed where the real window they are paired with is missing, so that
  real and fake share the <= 5 % of holes a bank window may have (D must not learn "holes
  mean real").
- Loss weights (``lambda_*``) are our defaults; the paper gives no values.

Determinism and resumption: the random numbers of step ``t`` on rank ``r`` come from a
generator seeded with ``(seed, r, t)``, so a run resumed from a checkpoint draws exactly what
the uninterrupted run would have drawn; on the CPU the losses repeat bit for bit.

Distributed: under ``torchrun`` (``WORLD_SIZE > 1``) each rank trains on its own draws (its
own shard of the patch bank), gradients are averaged with ``all_reduce`` after each backward,
BN statistics are averaged before a checkpoint, and only rank 0 writes.
"""

from __future__ import annotations

import hashlib
import io
import logging
import math
import os
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torch.distributed as dist
from prometheus_client import Counter, Gauge

from pirqa.errors import PirqaInputError
from pirqa.losses import (
    consistency_loss,
    d_loss,
    diff_augment,
    g_adv_loss,
    hidden_consistency_loss,
    rotation_regularity_loss,
    similarity_loss,
    spread_loss,
)
from pirqa.model import (
    DEPTH,
    GENERATOR_CONFIGS,
    ROT,
    DiscriminatorConfig,
    Generator,
    GeneratorConfig,
    VGG19Features,
    build_discriminator,
    check_channels_mask,
    composite,
    generator_state,
    load_trainable_state_dict,
    normalise_channels,
    save_generator,
    trainable_state_dict,
)
from pirqa.patchbank import PatchBank, window_for_height

log_ = logging.getLogger("pirqa.train")

LAST = "last.pt"  # full training state
GENERATOR = "generator.pt"  # generator only (config + weights), what inference loads
CHECKPOINT_KIND = "pirqa-train"

TRAIN_LOSS = Gauge("pirqa_train_loss", "Latest training loss, by term.", ["term"],
                   multiprocess_mode="mostrecent")
TRAIN_STEP = Gauge("pirqa_train_step", "Iteration the running training has reached.",
                   multiprocess_mode="mostrecent")
TRAIN_ITERATIONS = Counter("pirqa_train_iterations", "Training iterations done.")
TRAIN_SPEED = Gauge("pirqa_train_iterations_per_second", "Training throughput (this rank).",
                    multiprocess_mode="mostrecent")
TRAIN_LR = Gauge("pirqa_train_learning_rate", "Current generator learning rate.",
                 multiprocess_mode="mostrecent")
TRAIN_EVAL = Gauge("pirqa_train_eval", "Latest held-out evaluation, by metric.", ["metric"],
                   multiprocess_mode="mostrecent")


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs besides its data. Defaults: the paper's schedule."""

    generator: str = "tiny"  # a named GeneratorConfig: tiny | base
    observation: str = "patch"  # patch (ours) | mask (UAIR)
    discriminator: str = "projected"  # projected | patch
    use_sim: bool = True
    use_reg: bool = True
    gan_loss: str = "hinge"  # hinge | nonsat
    lambda_cons: float = 10.0
    lambda_reg: float = 1.0
    lambda_sim: float = 0.01  # Gram differences of deep VGG layers run into the hundreds
    holes: float = 0.25  # fraction of known pixels hidden from C per crop (0 = the paper)
    hole_shapes: str = "stamps"  # stamps (the images' own missing regions) | boxes
    cons_on: str = "hidden"  # hidden (known pixels hidden from C) | known (all known pixels)
    cons_kind: str = "l1"  # l1 | l2
    lambda_adv: float = 1.0
    adv_start: int = 0  # steps of reconstruction warm-up before the adversarial terms
    lambda_spread: float = 0.0  # local colour spread of hidden pixels against the truth's
    window: int | None = None  # D_w window; None: 64 for H=256, 96 for H=384, else H//4
    min_known: float = 0.95
    crop_width: int = 256  # columns of each training crop (full height)
    batch_size: int = 4
    lr: float = 3e-4
    lr_d: float | None = None  # None: same as lr
    betas: tuple[float, float] = (0.5, 0.999)
    lr_decay: float = 0.98
    lr_decay_every: int = 600
    max_steps: int = 1_000_000
    seed: int = 0
    amp: bool = True  # bfloat16 autocast on CUDA; ignored on the CPU
    checkpoint_every: int = 1000
    keep_every: int = 0  # also keep generator-<step>.pt every so many steps (0: never)
    time_budget_s: float = 0.0  # stop after this many seconds of training (0: no limit)
    log_every: int = 50
    eval_every: int = 0  # 0: only at the end (when eval images are given)
    eval_windows: int = 16
    sim_layers: int = 4  # VGG19 relu1_1 .. relu4_1
    sim_on_depth: bool = True  # a second VGG pass on the depth channel (as grey)
    augment: tuple[str, ...] = ("color", "translation", "cutout")
    disc_ndf: int = 64
    disc_resize: int | None = None  # projected D: resize windows first (None: as they are)
    device: str | None = None  # None: cuda:LOCAL_RANK if available, else cpu

    def __post_init__(self) -> None:
        checks = {
            "observation": self.observation in ("patch", "mask"),
            "discriminator": self.discriminator in ("projected", "patch"),
            "gan_loss": self.gan_loss in ("hinge", "nonsat"),
            "holes": 0.0 <= self.holes < 1.0,
            "hole_shapes": self.hole_shapes in ("stamps", "boxes"),
            "cons_on": self.cons_on in ("hidden", "known"),
            "cons_kind": self.cons_kind in ("l1", "l2"),
            "adv_start": self.adv_start >= 0,
            "lambda_spread": self.lambda_spread >= 0,
            "time_budget_s": self.time_budget_s >= 0,
            "batch_size": self.batch_size >= 1,
            "max_steps": self.max_steps >= 0,
            "crop_width": self.crop_width >= 8,
            "checkpoint_every": self.checkpoint_every >= 1,
            "log_every": self.log_every >= 1,
        }
        for name, ok in checks.items():
            if not ok:
                raise PirqaInputError(f"bad value {getattr(self, name)!r}", source=name)
        GeneratorConfig.named(self.generator)

    @classmethod
    def for_method(cls, method: str, **overrides: Any) -> TrainConfig:
        """The configuration of one of the paper's methods (see the module docstring)."""
        if method not in METHODS:
            raise PirqaInputError(f"unknown method {method!r}; choose one of {sorted(METHODS)}",
                                  source="method")
        return replace(METHODS[method], **overrides)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in fields(cls)}
        d = {k: v for k, v in d.items() if k in names}
        for key in ("betas", "augment"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)


# The CPU-first recipe: reconstruction of hidden known pixels (holes shaped like the images'
# own missing regions) with the local-spread term, then the paper's adversarial and L_sim
# terms as a fine-tune from step adv_start. Its ablations are the paper's, on the same recipe.
CPU_RECIPE = TrainConfig(holes=0.3, cons_on="hidden", cons_kind="l1", lambda_cons=1.0,
                         lambda_spread=1.0, lambda_adv=0.05, lambda_sim=0.002, adv_start=1500,
                         crop_width=128, use_reg=False, lr=2e-4, betas=(0.9, 0.999),
                         augment=("translation",))

METHODS = {
    # the CPU-first recipe: reconstruction of hidden known pixels (holes shaped like the
    # images' own missing regions) with the local-spread term, then the paper's adversarial
    # and L_sim terms as a fine-tune from step adv_start
    "ours_cpu": CPU_RECIPE,
    "ours_cpu_no_sim": replace(CPU_RECIPE, use_sim=False),
    "uair_cpu": replace(CPU_RECIPE, observation="mask"),
    "ssii_patch_cpu": replace(CPU_RECIPE, use_sim=False, discriminator="patch"),
    "reconstruction": replace(CPU_RECIPE, lambda_adv=0.0, lambda_spread=0.0, use_sim=False,
                              adv_start=10**9),
    # the warm-up alone, with a weaker spread term (how the shipped model's last 500 steps
    # were trained, from step 800 of ours_cpu: the full spread weight made streaks)
    "ours_cpu_warmup": replace(CPU_RECIPE, lambda_spread=0.25, adv_start=10**9),
    "ours": TrainConfig(),
    "uair": TrainConfig(observation="mask"),
    "ssii_patch": TrainConfig(observation="patch", use_sim=False, discriminator="patch"),
    "ours_no_sim": TrainConfig(use_sim=False),
    "ours_no_reg": TrainConfig(use_reg=False),
}


# ---------------------------------------------------------------------------------------------
# Checkpoint storage: a directory here, the object store in the services
# ---------------------------------------------------------------------------------------------


class CheckpointIO(Protocol):
    """Where checkpoints go: ``read`` returns None for a name never written."""

    def read(self, name: str) -> bytes | None: ...

    def write(self, name: str, data: bytes) -> None: ...


class DirectoryCheckpoints:
    """Checkpoints as files in a directory, written atomically (a kill never leaves half a
    file under the real name)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)

    def read(self, name: str) -> bytes | None:
        p = self.path / name
        return p.read_bytes() if p.exists() else None

    def write(self, name: str, data: bytes) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.path, prefix=f".{name}.")
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, self.path / name)


# ---------------------------------------------------------------------------------------------
# Data: normalised images, crops, holes, windows
# ---------------------------------------------------------------------------------------------


@dataclass
class TrainingData:
    """Training images in network space, with their ids and a manifest."""

    ids: list[str]
    x: list[torch.Tensor]  # (5, H, W) float32 each
    mask: list[torch.Tensor]  # (H, W) bool each
    manifest: list[dict[str, Any]]

    @property
    def height(self) -> int:
        return int(self.x[0].shape[1])

    @classmethod
    def from_images(cls, images: Iterable[Any]) -> TrainingData:
        """Accepts McopImage-like objects (``.channels``, ``.mask``), ``(channels, mask)``,
        ``(id, channels, mask)`` or ``(id, image)``. Ids default to a content hash."""
        ids, xs, masks, manifest = [], [], [], []
        for item in images:
            image_id, channels, mask = _unpack_image(item)
            channels, mask = check_channels_mask(channels, mask)
            digest = hashlib.sha1(channels.tobytes() + mask.tobytes()).hexdigest()
            image_id = image_id or digest[:16]
            x, stats = normalise_channels(channels, mask)
            ids.append(image_id)
            xs.append(torch.from_numpy(x))
            masks.append(torch.from_numpy(mask.copy()))
            manifest.append({"id": image_id, "sha1": digest, "height": int(mask.shape[0]),
                             "width": int(mask.shape[1]), "known": float(mask.mean()),
                             "depth_mean": stats.mean, "depth_std": stats.std})
        if not xs:
            raise PirqaInputError("no training images", source="images")
        heights = {x.shape[1] for x in xs}
        if len(heights) > 1:
            raise PirqaInputError(f"training images must share one height (256 or 384 rows); "
                                  f"got {sorted(heights)}: train one model per height",
                                  source="images")
        if len(set(ids)) != len(ids):
            raise PirqaInputError("training image ids must be unique", source="images")
        return cls(ids, xs, masks, manifest)

    def bank_items(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(id, channels, mask) for the patch bank: network-space channels suffice (the bank
        only needs the mask; its statistics are then in network space)."""
        return [(i, x.numpy(), m.numpy()) for i, x, m in zip(self.ids, self.x, self.mask,
                                                               strict=True)]

    def crops(self, rng: np.random.Generator, n: int, width: int
              ) -> tuple[torch.Tensor, torch.Tensor]:
        """``n`` full-height crops, uniform over all (image, start column) pairs.

        Returns x (n, 5, H, width) and mask (n, 1, H, width) float.
        """
        starts_per_image = np.array([x.shape[2] - width + 1 for x in self.x], dtype=np.float64)
        chosen = rng.choice(len(self.x), size=n, p=starts_per_image / starts_per_image.sum())
        xs, ms = [], []
        for k in chosen:
            s = int(rng.integers(0, int(starts_per_image[k])))
            xs.append(self.x[k][:, :, s:s + width])
            ms.append(self.mask[k][None, :, s:s + width])
        return torch.stack(xs), torch.stack(ms).float()

    def bank_windows(self, bank: PatchBank, rng: np.random.Generator, n: int, *, rank: int,
                     world_size: int) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        """``n`` real windows from ``D_w``: x (n, 5, w, w), mask (n, 1, w, w), top rows (n,)."""
        idx, ys, xs = bank.sample(n, rng, rank=rank, world_size=world_size)
        w = bank.window
        win = [self.x[k][:, y:y + w, x:x + w] for k, y, x in zip(idx, ys, xs, strict=True)]
        msk = [self.mask[k][None, y:y + w, x:x + w] for k, y, x in zip(idx, ys, xs, strict=True)]
        return torch.stack(win), torch.stack(msk).float(), np.asarray(ys)


def _unpack_image(item: Any) -> tuple[str | None, Any, Any]:
    if hasattr(item, "channels") and hasattr(item, "mask"):
        return None, item.channels, item.mask
    if len(item) == 2 and hasattr(item[1], "channels"):
        return str(item[0]), item[1].channels, item[1].mask
    if len(item) == 2:
        return None, item[0], item[1]
    return str(item[0]), item[1], item[2]


def hole_masks(rng: np.random.Generator, n: int, height: int, width: int, fraction: float
               ) -> torch.Tensor:
    """Random boxes covering about ``fraction`` of each ``height x width`` crop.

    Returns (n, 1, H, W) float, 1 where a pixel is hidden from the generator.
    """
    holes = np.zeros((n, 1, height, width), dtype=np.float32)
    if fraction <= 0:
        return torch.from_numpy(holes)
    for i in range(n):
        for _ in range(32):
            if holes[i].mean() >= fraction:
                break
            bh = int(rng.integers(max(height // 8, 1), max(height // 2, 2)))
            bw = int(rng.integers(max(width // 16, 1), max(width // 4, 2)))
            y, x = int(rng.integers(0, height - bh + 1)), int(rng.integers(0, width - bw + 1))
            holes[i, 0, y:y + bh, x:x + bw] = 1.0
    return torch.from_numpy(holes)


def stamp_holes(rng: np.random.Generator, masks: Sequence[torch.Tensor], n: int, width: int,
                fraction: float) -> torch.Tensor:
    """Holes shaped like the images' own missing regions.

    Each hole is the missing region of a random ``width``-column crop of one of ``masks``,
    shifted by a random number of rows and mirrored left-right at random, so the generator
    learns on the shapes erosion leaves (ragged tops, gaps between stones), not on boxes.
    Stamps are added until about ``fraction`` of the crop is covered.

    Returns (n, 1, H, width) float, 1 where a pixel is hidden.
    """
    height = int(masks[0].shape[0])
    holes = np.zeros((n, 1, height, width), dtype=bool)
    usable = [k for k, m in enumerate(masks) if m.shape[1] >= width]
    for i in range(n):
        for _ in range(8):  # a stamp that would hide most of the crop is passed over
            if holes[i].mean() >= fraction:
                break
            k = usable[int(rng.integers(len(usable)))]
            m = masks[k]
            s = int(rng.integers(0, m.shape[1] - width + 1))
            missing = ~m[:, s:s + width].numpy()
            missing = np.roll(missing, int(rng.integers(-height // 2, height // 2 + 1)), axis=0)
            if rng.random() < 0.5:
                missing = missing[:, ::-1]
            union = holes[i, 0] | missing
            if union.mean() <= max(2 * fraction, 0.1):
                holes[i, 0] = union
        if fraction > 0 and not holes[i].any():
            # every stamp was too big: an eroded structure's own image is mostly missing
            # (70-80 % under a guide), so whole stamps would hide all it shows. Use a piece
            # of the last one instead, a rectangle holding about ``fraction`` of the crop
            # (its own generator, so that images whose stamps fit draw exactly as before)
            piece = np.random.default_rng([i, k, s, height, width])
            ph = max(1, int(round(height * min(1.0, np.sqrt(fraction) * 1.5))))
            pw = max(1, int(round(width * min(1.0, np.sqrt(fraction) * 1.5))))
            r0 = int(piece.integers(0, height - ph + 1))
            c0 = int(piece.integers(0, width - pw + 1))
            holes[i, 0, r0:r0 + ph, c0:c0 + pw] = missing[r0:r0 + ph, c0:c0 + pw]
    return torch.from_numpy(holes.astype(np.float32))


def aligned_windows(x: torch.Tensor, rows: Sequence[int] | np.ndarray,
                    rng: np.random.Generator, w: int) -> torch.Tensor:
    """One ``w x w`` window per sample of x (B, C, H, W), at the given top rows (the rows of
    the real windows it is judged against, so position cannot tell them apart) and a random
    column."""
    width = x.shape[-1]
    cols = rng.integers(0, width - w + 1, size=x.shape[0])
    return torch.stack([x[i, :, int(y):int(y) + w, int(c):int(c) + w]
                        for i, (y, c) in enumerate(zip(rows, cols, strict=True))])


def hide_rotation(windows: torch.Tensor) -> torch.Tensor:
    """The discriminator's view: the rotation channel is the guide, known in real and fake
    alike, but its turns sit at different rows; zeroed so only content tells them apart."""
    return torch.cat([windows[:, :ROT], torch.zeros_like(windows[:, ROT:])], dim=1)


def random_windows(x: torch.Tensor, rng: np.random.Generator, w: int) -> torch.Tensor:
    """One ``w x w`` window per sample of x (B, C, H, W), uniform over positions."""
    _, _, h, width = x.shape
    ys = rng.integers(0, h - w + 1, size=x.shape[0])
    xs = rng.integers(0, width - w + 1, size=x.shape[0])
    return torch.stack([x[i, :, y:y + w, c:c + w] for i, (y, c) in enumerate(zip(ys, xs,
                                                                                strict=True))])


def adjacent_window_pairs(x: torch.Tensor, rng: np.random.Generator, w: int
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairs of touching ``w x w`` windows (side by side or one above the other) of x."""
    _, _, h, width = x.shape
    a, b = [], []
    for i in range(x.shape[0]):
        horizontal = width >= 2 * w and (h < 2 * w or rng.random() < 0.5)
        dy, dx = (0, w) if horizontal else (w, 0)
        y = int(rng.integers(0, h - w - dy + 1))
        c = int(rng.integers(0, width - w - dx + 1))
        a.append(x[i, :, y:y + w, c:c + w])
        b.append(x[i, :, y + dy:y + dy + w, c + dx:c + dx + w])
    return torch.stack(a), torch.stack(b)


def observe(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Masked observation: colour and depth zeroed where ``mask`` is 0 (rotation is known)."""
    return torch.cat([x[:, :ROT] * mask, x[:, ROT:]], dim=1)


def _vgg_inputs(windows: torch.Tensor, on_depth: bool) -> torch.Tensor:
    """(B, 5, w, w) windows -> (B or 2B, 3, w, w) VGG inputs: colour, and depth as grey."""
    rgb = windows[:, :3]
    if not on_depth:
        return rgb
    grey = torch.sigmoid(windows[:, DEPTH:DEPTH + 1]).expand(-1, 3, -1, -1)
    return torch.cat([rgb, grey], dim=0)


# ---------------------------------------------------------------------------------------------
# Distributed helpers (no-ops in a single process)
# ---------------------------------------------------------------------------------------------


def _init_distributed() -> tuple[int, int, bool]:
    """(rank, world_size, we_initialised) from the torchrun environment."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        if torch.cuda.is_available():
            # one GPU per rank: NCCL and every default-device allocation use this one
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group(backend)
        return dist.get_rank(), dist.get_world_size(), True
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), False
    return 0, 1, False


def _average_gradients(params: Sequence[torch.nn.Parameter], world: int) -> None:
    """All-reduce the gradients as one flat buffer (one collective per step, not one per
    tensor). Every parameter of G and D is used in every step, so all ranks agree on which
    gradients exist."""
    if world == 1:
        return
    grads = [p.grad for p in params if p.grad is not None]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= world
    offset = 0
    for g in grads:
        g.copy_(flat[offset:offset + g.numel()].view_as(g))
        offset += g.numel()


def _broadcast_state(module: torch.nn.Module, world: int) -> None:
    if world == 1:
        return
    for t in module.state_dict().values():
        dist.broadcast(t, src=0)


def _average_buffers(module: torch.nn.Module, world: int) -> None:
    """Average BN running statistics over ranks so the saved model saw all the data."""
    if world == 1:
        return
    for name, buf in module.named_buffers():
        if buf.is_floating_point() and "running" in name:
            dist.all_reduce(buf)
            buf /= world


def step_rng(seed: int, rank: int, step: int) -> np.random.Generator:
    """The random numbers of one step: a function of (seed, rank, step) only."""
    return np.random.default_rng([seed, rank, step])


# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------


@dataclass
class TrainResult:
    step: int  # the step reached
    history: list[dict[str, float]] = field(default_factory=list)  # this call's steps
    evaluation: dict[str, float] | None = None
    resumed_from: int | None = None
    generator: Generator | None = None  # the trained generator, in memory


def train(config: TrainConfig, images: Iterable[Any], *,
          out_dir: str | os.PathLike | None = None,
          checkpoint_io: CheckpointIO | None = None, resume: bool = True,
          log: Callable[[dict[str, Any]], None] | None = None,
          eval_images: Iterable[Any] | None = None, bank: PatchBank | None = None,
          init_from: str | os.PathLike | bytes | None = None,
          on_step: Callable[[int, Generator], bool | None] | None = None) -> TrainResult:
    """Train the completer on ``images`` (MCOP images of one height) with no ground truth.

    Parameters
    ----------
    config : TrainConfig
    images : iterable
        McopImage-like objects, ``(channels, mask)`` or ``(id, channels, mask)``.
    out_dir, checkpoint_io :
        Where ``last.pt`` (full state) and ``generator.pt`` (for inference) go; a directory or
        any object with ``read(name)``/``write(name, bytes)`` (the object store).
    resume : bool
        Continue from ``last.pt`` if there is one (from its step, not from 0).
    log : callable, optional
        Receives a dict of losses and throughput every ``log_every`` steps.
    eval_images : iterable, optional
        Held-out images; :func:`evaluate` runs on them every ``eval_every`` steps and at the end.
    bank : PatchBank, optional
        A prebuilt ``D_w`` over the same images (the services keep it in the object store);
        built here otherwise.
    init_from : path or bytes, optional
        A generator checkpoint to fine-tune from (ignored when resuming).
    on_step : callable, optional
        Called after every step of a single-process run (not under DDP) with ``(step,
        generator)``; a true return value stops the run there. Its time counts against
        ``time_budget_s``. The site adaptation scores snapshots with it.
    """
    # --- setup ---------------------------------------------------------------------------
    t_start = time.perf_counter()  # a time budget covers the set-up too
    rank, world, own_group = _init_distributed()
    if config.device:
        device = torch.device(config.device)
    elif torch.cuda.is_available():
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    else:
        device = torch.device("cpu")
    use_amp = config.amp and device.type == "cuda"
    log = log or (lambda record: log_.info("%s", record))
    store = checkpoint_io or (DirectoryCheckpoints(out_dir) if out_dir is not None else None)

    data = TrainingData.from_images(images)
    eval_data = list(eval_images) if eval_images is not None else None
    height = data.height
    window = config.window or window_for_height(height)
    crop_width = min(config.crop_width, min(x.shape[2] for x in data.x))
    if window > height or window > crop_width:
        raise PirqaInputError(f"window {window} does not fit {height}-row crops of "
                              f"{crop_width} columns", source="window")
    needs_bank = config.lambda_adv > 0 and config.adv_start < config.max_steps
    if bank is None and not needs_bank:
        bank = PatchBank(window=window, min_known=config.min_known)  # D never runs: empty
    elif bank is None:
        bank = PatchBank.build(data.bank_items(), window=window, min_known=config.min_known)
    elif bank.window != window or set(bank.image_ids) - set(data.ids):
        raise PirqaInputError("the patch bank does not index these images with this window",
                              source="bank")
    bank_to_data = np.array([data.ids.index(i) for i in bank.image_ids], dtype=np.int64)
    bank = replace(bank, image_index=bank_to_data[bank.image_index])  # rows -> data order

    torch.manual_seed(config.seed)  # same initial weights on every rank
    generator = Generator(GeneratorConfig.named(config.generator)).to(device)
    dconfig = DiscriminatorConfig(kind=config.discriminator, ndf=config.disc_ndf,
                                  resize=config.disc_resize)
    discriminator = build_discriminator(dconfig).to(device)
    # VGG's reflection padding needs >= 2 pixels: relu{k}_1 runs at 1/2^(k-1) of the window
    sim_layers = max(1, min(config.sim_layers, 5, int(math.log2(window))))
    vgg = VGG19Features(sim_layers).to(device) if config.use_sim else None
    g_params = list(generator.parameters())
    d_params = [p for p in discriminator.parameters() if p.requires_grad]
    opt_g = torch.optim.Adam(g_params, lr=config.lr, betas=config.betas)
    opt_d = torch.optim.Adam(d_params, lr=config.lr_d or config.lr, betas=config.betas)

    # --- schedule: x lr_decay every lr_decay_every iterations ---------------------------
    sched_g = torch.optim.lr_scheduler.StepLR(opt_g, config.lr_decay_every, config.lr_decay)
    sched_d = torch.optim.lr_scheduler.StepLR(opt_d, config.lr_decay_every, config.lr_decay)

    step, resumed_from = 0, None
    blob = store.read(LAST) if (store is not None and resume) else None
    if blob is not None:
        ckpt = torch.load(io.BytesIO(blob), map_location=device, weights_only=True)
        if ckpt.get("kind") != CHECKPOINT_KIND:
            raise PirqaInputError("not a Pirqa training checkpoint", source=LAST)
        saved = GeneratorConfig.from_dict(ckpt["generator"]["config"])
        if saved != generator.config:
            raise PirqaInputError(f"the checkpoint holds a {saved} generator, the config asks "
                                  f"for {generator.config}", source=LAST)
        generator.load_state_dict(ckpt["generator"]["state_dict"])
        load_trainable_state_dict(discriminator, ckpt["discriminator"]["state_dict"])
        opt_g.load_state_dict(ckpt["opt_g"])
        opt_d.load_state_dict(ckpt["opt_d"])
        sched_g.load_state_dict(ckpt["sched_g"])
        sched_d.load_state_dict(ckpt["sched_d"])
        step = resumed_from = int(ckpt["step"])
    elif init_from is not None:
        from pirqa.model import load_generator

        parent = load_generator(init_from, map_location=device)
        if parent.config != generator.config:
            raise PirqaInputError("the model to fine-tune has a different generator config",
                                  source="init_from")
        generator.load_state_dict(parent.state_dict())
    _broadcast_state(generator, world)
    _broadcast_state(discriminator, world)

    def save_checkpoint() -> None:
        _average_buffers(generator, world)
        if rank != 0 or store is None:
            return
        state = {
            "kind": CHECKPOINT_KIND, "version": 1, "step": step, "config": asdict(config),
            "generator": generator_state(generator),
            "discriminator": {"config": asdict(dconfig),
                              "state_dict": trainable_state_dict(discriminator)},
            "opt_g": opt_g.state_dict(), "opt_d": opt_d.state_dict(),
            "sched_g": sched_g.state_dict(), "sched_d": sched_d.state_dict(),
            "manifest": data.manifest, "window": window, "crop_width": crop_width,
            "world_size": world,
        }
        buf = io.BytesIO()
        torch.save(state, buf)
        store.write(LAST, buf.getvalue())
        store.write(GENERATOR, save_generator(generator))
        if config.keep_every and step % config.keep_every == 0:
            store.write(f"generator-{step:06d}.pt", save_generator(generator))

    # --- loop ----------------------------------------------------------------------------
    result = TrainResult(step=step, resumed_from=resumed_from)
    generator.train()
    discriminator.train()
    t_last, steps_since = time.perf_counter(), 0
    slowest = 0.0  # the slowest of the recent steps: a step must fit in what is left

    def out_of_time() -> bool:
        if not config.time_budget_s:
            return False
        return time.perf_counter() - t_start + slowest >= config.time_budget_s

    while step < config.max_steps:
        if out_of_time():
            break
        t_step = time.perf_counter()
        rng = step_rng(config.seed, rank, step)
        aug_gen = torch.Generator().manual_seed(int(rng.integers(2 ** 62)))

        def augment(t: torch.Tensor, aug_gen: torch.Generator = aug_gen) -> torch.Tensor:
            return diff_augment(t, config.augment, generator=aug_gen) if config.augment else t

        x, mask = data.crops(rng, config.batch_size, crop_width)  # (B,5,H,cw), (B,1,H,cw)
        if config.hole_shapes == "stamps":
            holes = stamp_holes(rng, data.mask, config.batch_size, crop_width, config.holes)
        else:
            holes = hole_masks(rng, config.batch_size, height, crop_width, config.holes)
        x, mask, holes = x.to(device), mask.to(device), holes.to(device)
        mask_in = mask * (1.0 - holes)  # what C is shown
        hidden = mask * holes  # known, hidden from C: where its answer can be checked
        adversarial = step >= config.adv_start and config.lambda_adv > 0
        real = real_mask = None
        if adversarial and config.observation == "patch":
            real, real_mask, rows = data.bank_windows(bank, rng, config.batch_size, rank=rank,
                                                      world_size=world)
            real, real_mask = real.to(device), real_mask.to(device)
        elif adversarial:  # UAIR: real masked crops; the completion re-masked with another's
            real, real_mask = data.crops(rng, config.batch_size, crop_width)
            real, real_mask = observe(real.to(device), real_mask.to(device)), real_mask.to(device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_amp):
            pred = generator.predict(x, mask_in)  # (B, 5, H, cw) raw
            out = composite(pred, x, mask_in)
            fake = None
            if adversarial:
                assert real is not None and real_mask is not None  # drawn above
                if config.observation == "patch":
                    # fake windows at the real windows' rows: position tells D nothing
                    fake = observe(aligned_windows(out, rows, rng, window), real_mask)
                else:
                    fake = observe(out, real_mask[torch.from_numpy(
                        rng.permutation(config.batch_size)).to(device)])

            # discriminator step
            if fake is not None and real is not None:
                loss_d = d_loss(discriminator(augment(hide_rotation(real))).float(),
                                discriminator(augment(hide_rotation(fake.detach()))).float(),
                                config.gan_loss)
        if fake is not None:
            opt_d.zero_grad(set_to_none=True)
            loss_d.backward()
            _average_gradients(d_params, world)
            opt_d.step()
        else:
            loss_d = torch.zeros(())

        # generator step
        for p in d_params:
            p.requires_grad_(False)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_amp):
            zero = out.new_zeros((), dtype=torch.float32)
            adv = g_adv_loss(discriminator(augment(hide_rotation(fake))).float(),
                             config.gan_loss) if fake is not None else zero
            if config.cons_on == "hidden":
                cons = hidden_consistency_loss(pred[:, :ROT].float(), x[:, :ROT], hidden,
                                               kind=config.cons_kind)
            else:
                cons = consistency_loss(pred.float(), x, mask)
            spread = spread_loss(pred[:, :3].float(), x[:, :3], hidden) \
                if config.lambda_spread > 0 else zero
            reg = rotation_regularity_loss(out[:, ROT].float()) if config.use_reg else zero
            if vgg is not None and adversarial:
                wa, wb = adjacent_window_pairs(out, rng, window)
                feats_a = [f.float() for f in vgg(_vgg_inputs(wa, config.sim_on_depth))]
                feats_b = [f.float() for f in vgg(_vgg_inputs(wb, config.sim_on_depth))]
                sim = similarity_loss(feats_a, feats_b)
            else:
                sim = zero
            loss_g = config.lambda_adv * adv + config.lambda_cons * cons \
                + config.lambda_reg * reg + config.lambda_sim * sim \
                + config.lambda_spread * spread
        opt_g.zero_grad(set_to_none=True)
        loss_g.backward()
        _average_gradients(g_params, world)
        opt_g.step()
        for p in d_params:
            p.requires_grad_(True)
        sched_g.step()
        if fake is not None:  # D's schedule counts its own steps (from adv_start)
            sched_d.step()
        step += 1
        steps_since += 1

        losses = {"step": step, "loss_d": loss_d.item(), "loss_g": loss_g.item(),
                  "adv": adv.item(), "cons": cons.item(), "reg": reg.item(), "sim": sim.item(),
                  "spread": spread.item()}
        result.history.append(losses)
        TRAIN_ITERATIONS.inc()
        slowest = max(0.8 * slowest, time.perf_counter() - t_step)
        if step % config.log_every == 0 or step == config.max_steps:
            now = time.perf_counter()
            speed = steps_since / max(now - t_last, 1e-9)
            t_last, steps_since = now, 0
            lr_now = float(sched_g.get_last_lr()[0])
            for term in ("loss_d", "loss_g", "adv", "cons", "reg", "sim", "spread"):
                TRAIN_LOSS.labels(term=term).set(float(losses[term]))
            TRAIN_STEP.set(step)
            TRAIN_SPEED.set(speed)
            TRAIN_LR.set(lr_now)
            if rank == 0:
                log({**losses, "lr": lr_now, "it_per_s": speed, "world_size": world})

        # --- eval ------------------------------------------------------------------------
        at_end = step == config.max_steps or out_of_time()
        if eval_data and rank == 0 and (at_end or (config.eval_every
                                                    and step % config.eval_every == 0)):
            result.evaluation = evaluate(generator, eval_data, n_windows=config.eval_windows,
                                         seed=config.seed, tile=crop_width)
            for metric, value in result.evaluation.items():
                TRAIN_EVAL.labels(metric=metric).set(value)
            log({"step": step, **{f"eval_{k}": v for k, v in result.evaluation.items()}})
            generator.train()

        # --- checkpoint --------------------------------------------------------------------
        stop = False
        if on_step is not None and world == 1:
            stop = bool(on_step(step, generator))
            generator.train()
        if step % config.checkpoint_every == 0 or at_end or stop:
            save_checkpoint()
        if stop:
            break
    result.step = step
    result.generator = generator.eval()
    if own_group:
        dist.barrier()
        dist.destroy_process_group()
    return result


# ---------------------------------------------------------------------------------------------
# Evaluation on held-out windows with synthetic masks
# ---------------------------------------------------------------------------------------------


def evaluate(generator: Generator, images: Iterable[Any], *, n_windows: int = 16,
             window: int | None = None, seed: int = 0, tile: int | None = None,
             baselines: Sequence[str] = ("telea", "mean")) -> dict[str, float]:
    """Held-out error of ``generator`` against the classical fills, on the same pixels.

    ``n_windows`` full-height crops of ``window`` columns (default 128) of the images, with
    stamp-shaped holes hiding observed pixels (:mod:`pirqa.evaluation.heldout`); the
    generator and each of ``baselines`` complete the same crops.

    Returns
    -------
    dict
        ``score`` (colour error + depth error in units of each crop's depth spread: lower is
        better), ``mae_rgb`` (0..1), ``mae_depth`` (metres), ``depth_near``, ``depth_far``,
        ``color_bias`` (/255), ``spread_ratio``, ``ssim``; the same with the prefix of each
        baseline (``telea_score`` ...; the mean fill is ``baseline_*``); ``vs_telea`` (mean
        paired score difference) with ``vs_telea_lo`` / ``vs_telea_hi`` (bootstrap 95 %);
        and ``n_windows``.
    """
    from pirqa.evaluation.heldout import classical_methods, make_cases, model_method, score_methods

    was_training = generator.training
    items = [_unpack_image(i) for i in images]
    items = [(i if i is not None else f"eval{k}", c, m) for k, (i, c, m) in enumerate(items)]
    if not items:
        raise PirqaInputError("no evaluation images", source="eval_images")
    cases = make_cases(items, n=n_windows, width=window or 128, seed=seed)
    methods = {"model": model_method(generator, tile=tile), **classical_methods(baselines)}
    scores = score_methods(cases, methods)
    generator.train(was_training)
    names = {"rgb_mae": "mae_rgb", "depth_mae": "mae_depth"}
    out: dict[str, float] = {"n_windows": float(len(cases))}
    for method in scores.methods:
        prefix = "" if method == "model" else ("baseline_" if method == "mean"
                                               else f"{method}_")
        for metric, value in scores.summary()[method].items():
            if metric != "n_cases":
                out[prefix + names.get(metric, metric)] = value
    if "telea" in scores.methods:
        diff = scores.paired("model", "telea", "score", seed=seed)
        out.update(vs_telea=diff["mean"], vs_telea_lo=diff["lo"], vs_telea_hi=diff["hi"])
    return out


# ---------------------------------------------------------------------------------------------
# Site adaptation: the paper's self-supervision, on the structure being completed
# ---------------------------------------------------------------------------------------------

ADAPT_BLOCK = 128  # columns per block; every HELD_OUT_EVERY-th block is held out for scoring
HELD_OUT_EVERY = 4
MIN_TRAIN_S = 5.0
ADAPT_STEPS = 150  # the default adaptation's steps (fewer when its time budget runs out)
ADAPT_SNAPSHOT_EVERY = 25  # the held-out blocks score the fine-tune every so many steps
# The adoption score (lower is better) on the held-out blocks: geometry (depth error in units
# of each crop's depth spread), the mean-colour error (bias, 0..1) and the distance of the
# local colour spread from the truth's, ADAPT_TEXTURE_WEIGHT * |log(spread ratio)| (a fill at
# half the truth's texture costs 0.035, about what a 9/255 colour bias costs). Per-pixel
# colour MAE is left out: it is lowest for a flat fill, so it turned down every fine-tune
# that gave the restoration texture (tower 9303: spread 0.34 -> 0.65 on the held-out blocks,
# geometry level, colour MAE 0.065 -> 0.10). A snapshot whose geometry is more than
# ADAPT_GEOMETRY_SLACK times the start's is never adopted: texture does not pay for geometry.
ADAPT_TEXTURE_WEIGHT = 0.05
ADAPT_GEOMETRY_SLACK = 1.01


def adaptation_score(held_out: Mapping[str, float]) -> float:
    """The adoption score of held-out metrics (``score_methods(...).summary()[method]``)."""
    return (geometry_score(held_out) + float(held_out["color_bias"]) / 255.0
            + ADAPT_TEXTURE_WEIGHT * abs(math.log(max(float(held_out["spread_ratio"]), 1e-3))))


def geometry_score(held_out: Mapping[str, float]) -> float:
    """The depth part of the held-out score (mean depth error / crop depth spread)."""
    return float(held_out["score"]) - float(held_out["rgb_mae"])


@dataclass
class AdaptResult:
    """What :func:`adapt` did: the generator to inpaint with and the evidence for it."""

    generator: Generator
    adopted: bool
    steps: int
    seconds: float
    score_before: float | None
    score_after: float | None
    reason: str = ""
    n_windows: int = 0
    start: str = "given"  # which starting model the adaptation began from (``alternatives``)
    start_scores: dict[str, float] = field(default_factory=dict)
    best_step: int = 0  # the snapshot kept (0: the start; adopted only when > 0)
    curve: list[tuple[int, float]] = field(default_factory=list)  # adoption score by step
    held_out: dict[int, dict[str, float]] = field(default_factory=dict)  # metrics by step

    def to_dict(self) -> dict[str, Any]:
        gain = (self.score_before - self.score_after
                if self.score_before is not None and self.score_after is not None else None)
        return {"adopted": self.adopted, "steps": self.steps, "seconds": round(self.seconds, 2),
                "score_before": self.score_before, "score_after": self.score_after,
                "gain": gain, "n_windows": self.n_windows, "reason": self.reason,
                "start": self.start, "start_scores": dict(self.start_scores),
                "best_step": self.best_step,
                "curve": [[int(k), float(v)] for k, v in self.curve],
                "held_out": {str(k): {m: float(v) for m, v in d.items()}
                             for k, d in self.held_out.items()}}


def named_config(generator: Generator) -> str:
    """The name in ``GENERATOR_CONFIGS`` of ``generator``'s configuration."""
    for name, cfg in GENERATOR_CONFIGS.items():
        if cfg == generator.config:
            return name
    raise PirqaInputError(f"adaptation needs a named generator config (one of "
                          f"{sorted(GENERATOR_CONFIGS)}), got {generator.config}",
                          source="model")


def adapt(generator: Generator, image: Any, *, budget_s: float,
          progress: Callable[[float], None] | None = None, seed: int = 0,
          config: TrainConfig | None = None,
          alternatives: Sequence[tuple[str, Generator]] = (),
          max_steps: int = ADAPT_STEPS, snapshot_every: int = ADAPT_SNAPSHOT_EVERY,
          on_snapshot: Callable[[int, dict[str, float], Generator], None] | None = None
          ) -> AdaptResult:
    """Fine-tune ``generator`` on one structure's own observed pixels within ``budget_s``.

    The image's columns are cut into blocks of ``ADAPT_BLOCK``; every ``HELD_OUT_EVERY``-th
    block is held out (never trained on) and scored with stamp-shaped holes
    (:func:`adaptation_score`: geometry, colour bias and texture; lower is better); the rest
    is the training data (the reconstruction recipe: hidden known pixels, stamp holes, the
    local-spread term). The held-out blocks score the start and the fine-tune every
    ``snapshot_every`` steps and at its end (early stopping on held-out columns); the
    best-scoring snapshot whose geometry is within ``ADAPT_GEOMETRY_SLACK`` of the start's is
    kept, and it is adopted only if it scores better than the start. The training never sees the
    held-out blocks; choosing the best of a few snapshots on them is the usual early-stopping
    choice on a validation set (its score is the minimum of a few, so slightly optimistic).
    The budget covers the scoring as well as the training.

    Parameters
    ----------
    generator : the starting model (not modified).
    image : McopImage-like (``channels``, ``mask``) or ``(channels, mask)``.
    budget_s : seconds for everything; 0 disables.
    progress : called with the fraction of the budget used.
    alternatives : other starting models by name (the weights an earlier structure of the
        same site adapted): each is scored on the held-out blocks too (while the budget
        allows), and the adaptation starts from whichever scores best (``start``;
        ``"given"`` for ``generator``). The result's generator is the best start when the
        fine-tune does not beat it.
    max_steps : training steps at most (``ADAPT_STEPS``; fewer when the budget runs out
        first). With a budget the machine cannot exhaust, the adaptation is deterministic.
    snapshot_every : steps between held-out scorings (0: only at the end).
    on_snapshot : called with ``(step, held-out metrics, generator)`` at each scoring after
        the start (for benches: the generator is the live one; copy what you keep).

    Returns
    -------
    AdaptResult
    """
    import copy

    from pirqa.evaluation.heldout import make_cases, model_method, score_methods

    t0 = time.perf_counter()
    if budget_s < 0:
        raise PirqaInputError(f"the adaptation budget must be >= 0 minutes, got {budget_s}",
                              source="adapt_minutes")
    if max_steps < 0 or snapshot_every < 0:
        raise PirqaInputError(f"adaptation steps must be >= 0, got {max_steps} "
                              f"(snapshots every {snapshot_every})", source="adapt_steps")

    def skipped(reason: str, before: float | None = None, n: int = 0) -> AdaptResult:
        return AdaptResult(generator, False, 0, time.perf_counter() - t0, before, None,
                           reason, n)

    if budget_s == 0 or max_steps == 0:
        return skipped("disabled")
    _, channels, mask = _unpack_image(image)
    channels, mask = check_channels_mask(channels, mask)
    width = mask.shape[1]
    n_blocks = width // ADAPT_BLOCK
    held = [b for b in range(n_blocks) if b % HELD_OUT_EVERY == 1]
    if n_blocks < 3 or not held:
        return skipped(f"too narrow to hold out columns: {width} columns "
                       f"(needs {3 * ADAPT_BLOCK})")
    held_items = [(f"held{b}", channels[:, :, b * ADAPT_BLOCK:(b + 1) * ADAPT_BLOCK],
                   mask[:, b * ADAPT_BLOCK:(b + 1) * ADAPT_BLOCK]) for b in held]
    segments, lo = [], 0
    for b in [*held, None]:
        hi = width if b is None else b * ADAPT_BLOCK
        if hi - lo >= ADAPT_BLOCK:
            segments.append((f"cols{lo}", channels[:, :, lo:hi], mask[:, lo:hi]))
        lo = hi + ADAPT_BLOCK if b is not None else hi
    try:
        cases = make_cases(held_items, n=8, width=ADAPT_BLOCK, seed=seed, min_known=0.08)
    except PirqaInputError:
        return skipped("no held-out column block has enough observed pixels to score")

    def metrics(g: Generator) -> dict[str, float]:
        was_training = g.training
        g.eval()
        with torch.no_grad():
            summary = score_methods(cases, {"m": model_method(g)}).summary()["m"]
        g.train(was_training)
        return summary

    t_score = time.perf_counter()
    starts = {"given": generator, **dict(alternatives)}
    start_metrics = {"given": metrics(generator)}
    t_score = time.perf_counter() - t_score
    for name, alternative in alternatives:  # as many as the budget can score
        if budget_s - (time.perf_counter() - t0) < 1.2 * t_score:
            break
        start_metrics[name] = metrics(alternative)
    start_scores = {k: adaptation_score(v) for k, v in start_metrics.items()}
    start = min(start_scores, key=lambda k: (start_scores[k], k != "given"))
    generator, before = starts[start], start_scores[start]
    held_out_by_step = {0: start_metrics[start]}
    geometry_limit = ADAPT_GEOMETRY_SLACK * geometry_score(start_metrics[start])
    # the scoring after training costs what one before did; steps stop before the limit
    remaining = budget_s - (time.perf_counter() - t0) - 1.3 * t_score - 2.0
    if remaining < MIN_TRAIN_S:
        out = skipped(f"budget too small: scoring alone takes {t_score:.0f} s", before,
                      len(cases))
        return replace(out, start=start, start_scores=start_scores,
                       held_out=held_out_by_step)
    base = config or replace(CPU_RECIPE, lambda_adv=0.0, use_sim=False, batch_size=2,
                             lr=1e-4, max_steps=10**9, checkpoint_every=10**9, log_every=5,
                             seed=seed)
    cfg = replace(base, generator=named_config(generator), time_budget_s=remaining,
                  max_steps=min(base.max_steps, max_steps),
                  crop_width=min(base.crop_width, min(s[2].shape[1] for s in segments)))
    t_train = time.perf_counter()

    def log(record: dict[str, Any]) -> None:
        if progress is not None:
            progress(min((time.perf_counter() - t0) / budget_s, 1.0))

    curve: list[tuple[int, float]] = []
    best: dict[str, Any] = {"step": 0, "score": before, "state": None}

    def snapshot(step: int, g: Generator) -> None:
        held_out = metrics(g)
        value = adaptation_score(held_out)
        curve.append((step, value))
        held_out_by_step[step] = held_out
        if on_snapshot is not None:
            on_snapshot(step, held_out, g)
        if value < best["score"] and geometry_score(held_out) <= geometry_limit:
            best.update(step=step, score=value, state=copy.deepcopy(g.state_dict()))

    def on_step(step: int, g: Generator) -> bool:
        # a snapshot is scored only when the scoring of the end still fits after it
        fits = time.perf_counter() - t0 + 2.3 * t_score < budget_s
        if snapshot_every and step % snapshot_every == 0 and step < cfg.max_steps and fits:
            snapshot(step, g)
        return False

    result = train(cfg, segments, log=log, init_from=save_generator(generator),
                   on_step=on_step)
    assert result.generator is not None  # train() always returns its generator
    tuned = result.generator
    if not curve or curve[-1][0] != result.step:
        snapshot(result.step, tuned)
    tuned.eval()
    seconds = time.perf_counter() - t0
    adopted = best["state"] is not None
    if adopted:
        tuned.load_state_dict(best["state"])
    after = curve[-1][1] if not adopted else best["score"]
    log_.info("adaptation: %d steps in %.0f s of training, held-out score %.4f -> %.4f "
              "(best at step %d of %s)", result.step, time.perf_counter() - t_train, before,
              after, best["step"], [round(v, 4) for _, v in curve])
    return AdaptResult(tuned if adopted else generator, adopted, result.step, seconds, before,
                       after, f"better on the held-out columns at step {best['step']}"
                       if adopted else "no snapshot better on the held-out columns: kept the "
                       "starting model", len(cases), start=start, start_scores=start_scores,
                       best_step=int(best["step"]), curve=curve, held_out=held_out_by_step)


def read_checkpoint(data: bytes) -> dict[str, Any]:
    """The contents of a ``last.pt`` (step, config, manifest, ...), e.g. for the services."""
    ckpt = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    if not (isinstance(ckpt, dict) and ckpt.get("kind") == CHECKPOINT_KIND):
        raise PirqaInputError("not a Pirqa training checkpoint", source="checkpoint")
    return ckpt


__all__ = ["CPU_RECIPE", "METHODS", "AdaptResult", "CheckpointIO", "DirectoryCheckpoints",
           "TrainConfig", "TrainResult", "TrainingData", "adapt", "adaptation_score", "evaluate",
           "geometry_score", "hole_masks", "named_config",
           "read_checkpoint", "stamp_holes", "train"]
