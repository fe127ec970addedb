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
from collections.abc import Callable, Iterable, Sequence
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
    rotation_regularity_loss,
    similarity_loss,
)
from pirqa.model import (
    DEPTH,
    ROT,
    DiscriminatorConfig,
    Generator,
    GeneratorConfig,
    VGG19Features,
    build_discriminator,
    check_channels_mask,
    composite,
    generator_state,
    inpaint,
    load_trainable_state_dict,
    normalise_channels,
    save_generator,
    trainable_state_dict,
)
from pirqa.patchbank import PatchBank, large_window_bank, window_for_height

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


METHODS = {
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
                     world_size: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``n`` real windows from ``D_w``: x (n, 5, w, w) and mask (n, 1, w, w)."""
        idx, ys, xs = bank.sample(n, rng, rank=rank, world_size=world_size)
        w = bank.window
        win = [self.x[k][:, y:y + w, x:x + w] for k, y, x in zip(idx, ys, xs, strict=True)]
        msk = [self.mask[k][None, y:y + w, x:x + w] for k, y, x in zip(idx, ys, xs, strict=True)]
        return torch.stack(win), torch.stack(msk).float()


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
          init_from: str | os.PathLike | bytes | None = None) -> TrainResult:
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
    """
    # --- setup ---------------------------------------------------------------------------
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
    if bank is None:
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

    # --- loop ----------------------------------------------------------------------------
    result = TrainResult(step=step, resumed_from=resumed_from)
    generator.train()
    discriminator.train()
    t_last, steps_since = time.perf_counter(), 0
    while step < config.max_steps:
        rng = step_rng(config.seed, rank, step)
        aug_gen = torch.Generator().manual_seed(int(rng.integers(2 ** 62)))

        def augment(t: torch.Tensor, aug_gen: torch.Generator = aug_gen) -> torch.Tensor:
            return diff_augment(t, config.augment, generator=aug_gen) if config.augment else t

        x, mask = data.crops(rng, config.batch_size, crop_width)  # (B,5,H,cw), (B,1,H,cw)
        holes = hole_masks(rng, config.batch_size, height, crop_width, config.holes)
        x, mask, holes = x.to(device), mask.to(device), holes.to(device)
        mask_in = mask * (1.0 - holes)  # what C is shown
        if config.observation == "patch":
            real, real_mask = data.bank_windows(bank, rng, config.batch_size, rank=rank,
                                                world_size=world)
            real, real_mask = real.to(device), real_mask.to(device)
        else:  # UAIR: real masked crops; the completion is re-masked with another crop's mask
            real, real_mask = data.crops(rng, config.batch_size, crop_width)
            real, real_mask = observe(real.to(device), real_mask.to(device)), real_mask.to(device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_amp):
            pred = generator.predict(x, mask_in)  # (B, 5, H, cw) raw
            out = composite(pred, x, mask_in)
            if config.observation == "patch":
                fake = observe(random_windows(out, rng, window), real_mask)
            else:
                fake = observe(out, real_mask[torch.from_numpy(
                    rng.permutation(config.batch_size)).to(device)])

            # discriminator step
            loss_d = d_loss(discriminator(augment(real)).float(),
                            discriminator(augment(fake.detach())).float(), config.gan_loss)
        opt_d.zero_grad(set_to_none=True)
        loss_d.backward()
        _average_gradients(d_params, world)
        opt_d.step()

        # generator step
        for p in d_params:
            p.requires_grad_(False)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_amp):
            adv = g_adv_loss(discriminator(augment(fake)).float(), config.gan_loss)
            cons = consistency_loss(pred.float(), x, mask)
            reg = rotation_regularity_loss(out[:, ROT].float()) if config.use_reg \
                else out.new_zeros((), dtype=torch.float32)
            if vgg is not None:
                wa, wb = adjacent_window_pairs(out, rng, window)
                feats_a = [f.float() for f in vgg(_vgg_inputs(wa, config.sim_on_depth))]
                feats_b = [f.float() for f in vgg(_vgg_inputs(wb, config.sim_on_depth))]
                sim = similarity_loss(feats_a, feats_b)
            else:
                sim = out.new_zeros((), dtype=torch.float32)
            loss_g = adv + config.lambda_cons * cons + config.lambda_reg * reg \
                + config.lambda_sim * sim
        opt_g.zero_grad(set_to_none=True)
        loss_g.backward()
        _average_gradients(g_params, world)
        opt_g.step()
        for p in d_params:
            p.requires_grad_(True)
        sched_g.step()
        sched_d.step()
        step += 1
        steps_since += 1

        losses = {"step": step, "loss_d": loss_d.item(), "loss_g": loss_g.item(),
                  "adv": adv.item(), "cons": cons.item(), "reg": reg.item(), "sim": sim.item()}
        result.history.append(losses)
        TRAIN_ITERATIONS.inc()
        if step % config.log_every == 0 or step == config.max_steps:
            now = time.perf_counter()
            speed = steps_since / max(now - t_last, 1e-9)
            t_last, steps_since = now, 0
            lr_now = sched_g.get_last_lr()[0]
            for term in ("loss_d", "loss_g", "adv", "cons", "reg", "sim"):
                TRAIN_LOSS.labels(term=term).set(losses[term])
            TRAIN_STEP.set(step)
            TRAIN_SPEED.set(speed)
            TRAIN_LR.set(lr_now)
            if rank == 0:
                log({**losses, "lr": lr_now, "it_per_s": speed, "world_size": world})

        # --- eval ------------------------------------------------------------------------
        at_end = step == config.max_steps
        if eval_data and rank == 0 and (at_end or (config.eval_every
                                                    and step % config.eval_every == 0)):
            result.evaluation = evaluate(generator, eval_data, n_windows=config.eval_windows,
                                         seed=config.seed, tile=crop_width)
            for metric, value in result.evaluation.items():
                TRAIN_EVAL.labels(metric=metric).set(value)
            log({"step": step, **{f"eval_{k}": v for k, v in result.evaluation.items()}})
            generator.train()

        # --- checkpoint --------------------------------------------------------------------
        if step % config.checkpoint_every == 0 or at_end:
            save_checkpoint()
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
             window: int | None = None, hole_fraction: float = 0.4, seed: int = 0,
             tile: int | None = None, context: int | None = None) -> dict[str, float]:
    """Masked-region error of ``generator`` where the truth is known.

    Windows of ``window`` (default 128, or half the height for small images) with >= 95 %
    known pixels are taken from the images (:func:`pirqa.patchbank.large_window_bank`,
    non-overlapping); inside each a random set of boxes covering ``hole_fraction`` of it is
    hidden; the generator completes a full-height crop around the window (``context``
    columns either side); the error is measured on the hidden, originally known pixels.

    Returns
    -------
    dict
        ``mae_rgb`` (0..1), ``mae_depth`` (metres), ``score`` (``mae_rgb`` plus the depth error
        in units of each image's depth spread: lower is better, what promotion compares),
        the same three for the mean-fill baseline (``baseline_*``), and ``n_windows``.
    """
    items = [_unpack_image(i) for i in images]
    items = [(i if i is not None else f"eval{k}", *check_channels_mask(c, m))
             for k, (i, c, m) in enumerate(items)]
    if not items:
        raise PirqaInputError("no evaluation images", source="eval_images")
    height = items[0][2].shape[0]
    window = window or min(128, height // 2)
    context = window if context is None else context
    bank = large_window_bank([(i, c, m) for i, c, m in items], window=window,
                             stride=max(window // 16, 1))
    rng = np.random.default_rng([seed, 7])
    if len(bank) == 0:
        raise PirqaInputError(f"no {window}x{window} window with 95% known pixels in the "
                              "evaluation images", source="eval_images")
    idx, ys, xs = bank.sample_non_overlapping(n_windows, rng)
    was_training = generator.training
    rows: list[tuple[float, float, float, float, float]] = []
    for k, y, x in zip(idx, ys, xs, strict=True):
        _, channels, mask = items[int(k)]
        lo, hi = max(int(x) - context, 0), min(int(x) + window + context, mask.shape[1])
        ch, m = channels[:, :, lo:hi], mask[:, lo:hi].copy()
        holes = hole_masks(rng, 1, window, window, hole_fraction)[0, 0].numpy() > 0
        hidden = np.zeros_like(m)
        hidden[y:y + window, x - lo:x - lo + window] = holes & m[y:y + window,
                                                                 x - lo:x - lo + window]
        if not hidden.any():
            continue
        shown = m & ~hidden
        out = inpaint(generator, ch, shown, tile=tile)
        truth = ch[:, hidden]
        spread = max(float(np.std(ch[DEPTH][shown])), 1e-3)
        mean_fill = np.array([ch[c][shown].mean() for c in range(4)])[:, None]
        mae_rgb = float(np.abs(out[:3, hidden] - truth[:3]).mean())
        mae_depth = float(np.abs(out[DEPTH, hidden] - truth[DEPTH]).mean())
        base_rgb = float(np.abs(mean_fill[:3] - truth[:3]).mean())
        base_depth = float(np.abs(mean_fill[3] - truth[DEPTH]).mean())
        rows.append((mae_rgb, mae_depth, base_rgb, base_depth, spread))
    generator.train(was_training)
    if not rows:
        raise PirqaInputError("no evaluation window had a pixel to hide", source="eval_images")
    a = np.array(rows)
    return {
        "mae_rgb": float(a[:, 0].mean()), "mae_depth": float(a[:, 1].mean()),
        "score": float((a[:, 0] + a[:, 1] / a[:, 4]).mean()),
        "baseline_mae_rgb": float(a[:, 2].mean()), "baseline_mae_depth": float(a[:, 3].mean()),
        "baseline_score": float((a[:, 2] + a[:, 3] / a[:, 4]).mean()),
        "n_windows": float(len(rows)),
    }


def read_checkpoint(data: bytes) -> dict[str, Any]:
    """The contents of a ``last.pt`` (step, config, manifest, ...), e.g. for the services."""
    ckpt = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    if not (isinstance(ckpt, dict) and ckpt.get("kind") == CHECKPOINT_KIND):
        raise PirqaInputError("not a Pirqa training checkpoint", source="checkpoint")
    return ckpt


__all__ = ["METHODS", "CheckpointIO", "DirectoryCheckpoints", "TrainConfig", "TrainResult",
           "TrainingData", "evaluate", "hole_masks", "read_checkpoint", "train"]
