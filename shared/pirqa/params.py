"""The params of each job kind: one pydantic model per kind, the contract of a job.

The API validates a submission with these models at the door (a 422 naming the field) and the
worker reads the job's stored params with the very same model (:func:`parse_params`), so a
setting has one name, one type, one range and one default everywhere. The job kinds are
defined here once (:data:`JOB_KINDS`); the database, the queue and the API take them from here.

No heavy imports: the API imports this module, and it must not load torch, Numba or the
geometry kernels. The guide is validated into plain JSON values here and turned into a
:class:`pirqa.mcop.GuideProfile` by the worker (:func:`pirqa.mcop.project.parse_guide`).
"""

from __future__ import annotations

import json
import math
from itertools import pairwise
from typing import Annotated, Any, Literal, get_args

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
)

from pirqa.errors import PirqaInputError

# the training methods and generator sizes the trainer knows (pirqa.train.METHODS and
# pirqa.model.GENERATOR_CONFIGS; a unit test keeps the lists equal without the API loading torch)
TrainMethod = Literal["ours_cpu", "ours_cpu_no_sim", "uair_cpu", "ssii_patch_cpu",
                      "reconstruction", "ours_cpu_warmup", "ours", "uair", "ssii_patch",
                      "ours_no_sim", "ours_no_reg"]
Generator = Literal["tiny", "tiny-patchmatch", "tiny-course", "base"]
CompletionMethod = Literal["model", "telea", "ns", "patchmatch", "quilt"]
TRAIN_METHODS: tuple[str, ...] = get_args(TrainMethod)
GENERATORS: tuple[str, ...] = get_args(Generator)
COMPLETION_METHODS: tuple[str, ...] = get_args(CompletionMethod)
MIN_GUIDE_M, MAX_GUIDE_M = 0.05, 100.0


# ---------------------------------------------------------------------------------------------
# the guide: one setting, the same accepted forms on the CLI and in job params


def _height(value: Any, what: str = "a guide height") -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{what} must be a number of metres, got {value!r}")
    if not MIN_GUIDE_M <= value <= MAX_GUIDE_M:
        raise ValueError(f"{what} must be between {MIN_GUIDE_M} and {MAX_GUIDE_M} m, "
                         f"got {value}")
    return float(value)


def guide_value(value: Any) -> float | list[float] | dict[str, Any] | None:
    """Validate a guide as a client gives it; return it as plain JSON values.

    Accepted: a height in metres; a list of heights at equal steps along the footprint;
    ``{"height_m": h}``; ``{"per_metre": [h, ...]}``; ``{"outline": [[distance_m, height_m],
    ...]}``; or the command line's text for any of these (``"2.5"``, ``"1.2,1.5,2"``, a JSON
    object). Raises ValueError naming what is wrong.
    """
    if value is None:
        return None
    if isinstance(value, str):
        text = value.strip()
        if text.startswith(("{", "[")):
            try:
                return guide_value(json.loads(text))
            except json.JSONDecodeError as exc:
                raise ValueError(f"the guide is not valid JSON: {exc}") from None
        try:
            numbers = [float(x) for x in text.split(",") if x.strip()]
        except ValueError:
            raise ValueError(f"{text!r} is not a height, a list of heights or a JSON "
                             "guide") from None
        if not numbers:
            raise ValueError("give at least one height")
        return guide_value(numbers[0] if len(numbers) == 1 else numbers)
    if isinstance(value, list | tuple):
        if not value:
            raise ValueError("a list of guide heights must not be empty")
        return [_height(v) for v in value]
    if isinstance(value, dict):
        if len(value) != 1 or next(iter(value)) not in ("height_m", "per_metre", "outline"):
            raise ValueError("a guide object has exactly one of height_m, per_metre or outline, "
                             f"got {sorted(value)}")
        (name, inner), = value.items()
        if name == "height_m":
            return _height(inner)
        if name == "per_metre":
            if not isinstance(inner, list | tuple) or not inner:
                raise ValueError("per_metre is a non-empty list of heights")
            return {"per_metre": [_height(v) for v in inner]}
        if not isinstance(inner, list | tuple) or len(inner) < 2 or not all(
                isinstance(p, list | tuple) and len(p) == 2 for p in inner):
            raise ValueError("a guide outline is a list of at least two [distance_m, height_m] "
                             "pairs")
        distances = [float(p[0]) for p in inner if not isinstance(p[0], bool)
                     and isinstance(p[0], int | float) and math.isfinite(p[0])]
        if len(distances) != len(inner) or any(b <= a for a, b in pairwise(distances)):
            raise ValueError("the outline's distances must be numbers that increase")
        return {"outline": [[d, _height(p[1])] for d, p in zip(distances, inner, strict=True)]}
    return _height(value)


GuideHeight = Annotated[
    float | list[float] | dict[str, Any] | None,
    BeforeValidator(guide_value),
    Field(description="the wall's height to fill up to: metres, a list of heights along the "
                      "footprint, or {height_m | per_metre | outline}; default: the "
                      "structure's expected height"),
]


# ---------------------------------------------------------------------------------------------
# a completion's choices: the same checks and messages for pirqa complete and the job

DEFAULT_ADAPT_MINUTES = 3.0  # site adaptation's budget
DEFAULT_MIN_OBSERVED = 0.10  # share of the faces below the guide that must have been observed


def method_value(value: Any) -> str:
    """A completion method (:data:`COMPLETION_METHODS`); raise ValueError naming them."""
    if not isinstance(value, str) or value not in COMPLETION_METHODS:
        raise ValueError(f"unknown method {value!r}; use one of {', '.join(COMPLETION_METHODS)}")
    return value


def adapt_minutes_value(value: Any) -> float:
    """A site-adaptation budget in minutes: finite and not negative (0 disables it)."""
    if isinstance(value, bool) or not isinstance(value, int | float) \
            or not math.isfinite(value) or value < 0:
        raise ValueError(f"the adaptation budget must be 0 or more minutes (0: no adaptation), "
                         f"got {value!r}")
    return float(value)


def min_observed_value(value: Any) -> float:
    """An evidence threshold: a share of the faces between 0 and 1."""
    if isinstance(value, bool) or not isinstance(value, int | float) \
            or not math.isfinite(value) or not 0 <= value <= 1:
        raise ValueError(f"the minimum observed share must be between 0 and 1 (e.g. "
                         f"{DEFAULT_MIN_OBSERVED}), got {value!r}")
    return float(value)


# ---------------------------------------------------------------------------------------------
# one model per job kind


class _Params(BaseModel):
    # strict: a number is a JSON number (not "3", not true), a list a list
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class ProjectParams(_Params):
    """Params of a ``project`` job: the structure's cloud cut out and projected to MCOP."""

    pixel_size: float | None = Field(None, ge=0.002, le=0.5, allow_inf_nan=False,
                                     description="metres; default 0.02, coarser where the "
                                                 "guide needs it")
    height_px: int | None = Field(None, ge=32, le=4096,
                                  description="image height; default: what holds the guide")
    camera_distance: float = Field(0.25, ge=0.01, le=5.0, allow_inf_nan=False)
    crop_buffer_m: float = Field(1.5, ge=0.0, le=50.0, allow_inf_nan=False)
    guide_height: GuideHeight = None


class CompleteParams(_Params):
    """Params of a ``complete`` job: project, inpaint, reproject, merge and mesh one structure."""

    guide_height: GuideHeight = None
    pixel_size: float | None = Field(None, ge=0.002, le=0.5, allow_inf_nan=False,
                                     description="metres; default 0.02, coarser where the "
                                                 "guide needs it")
    height_px: int | None = Field(None, ge=32, le=4096,
                                  description="image rows; default: what holds the guide")
    tile: int = Field(1024, ge=64, le=1 << 20, description="inference tile width, pixels")
    mesh: bool = True
    mesh_depth: int = Field(9, ge=5, le=11, description="Poisson octree depth of the mesh")
    crop_buffer_m: float = Field(1.5, ge=0.0, le=50.0, allow_inf_nan=False)
    method: Annotated[CompletionMethod, BeforeValidator(method_value)] = Field(
        "model", description="inpainting: the team's model, or a classical baseline")
    adapt_minutes: Annotated[float, BeforeValidator(adapt_minutes_value)] = Field(
        DEFAULT_ADAPT_MINUTES, description="fine-tuning budget on this structure's own intact "
                                           "windows (0: no adaptation)")
    min_observed: Annotated[float, BeforeValidator(min_observed_value)] = Field(
        DEFAULT_MIN_OBSERVED, description="refuse a structure whose faces below the guide are "
                                          "observed less than this share")


class TrainParams(_Params):
    """Params of a ``train`` job. ``None`` means: the method's (or the parent's) choice."""

    method: TrainMethod = Field("ours_cpu", description="the training recipe (default: the "
                                "CPU-first recipe of the shipped model and site adaptation)")
    steps: int = Field(2000, ge=1, le=1_000_000)
    crop_width: int = Field(128, ge=16, le=1 << 16)
    batch_size: int = Field(4, ge=1, le=256)
    seed: int = Field(0, ge=0, le=2**31 - 1)
    generator: Generator | None = Field(
        None, description="None: the parent's configuration, else tiny")
    discriminator: Literal["projected", "patch"] | None = None
    disc_ndf: int | None = Field(None, ge=4, le=512,
                                 description="discriminator width (None: the default 64)")
    use_sim: bool | None = None
    use_reg: bool | None = None
    checkpoint_every: int | None = Field(None, ge=1, le=1_000_000,
                                         description="None: about 20 checkpoints per run")
    held_out: float = Field(0.25, ge=0.05, le=0.5, allow_inf_nan=False,
                            description="fraction of each image's columns kept for evaluation")
    eval_windows: int = Field(16, ge=16, le=1024,
                              description="held-out cases the promotion gate scores every "
                                          "method on (at least 16: fewer decide nothing)")
    init_from: str = Field("active", min_length=1, max_length=64,
                           description="active (the scope's active version, else the model "
                                       "shipped with Pirqa) | shipped | none (from scratch) | "
                                       "a model version id")
    scope: Literal["team", "shared"] = "team"
    data: list[Annotated[str, Field(min_length=1, max_length=64)]] | None = Field(
        None, min_length=1, description="projection job ids; None: all current images")

    @field_validator("init_from")
    @classmethod
    def _shipped_is_tiny(cls, value: str, info: ValidationInfo) -> str:
        generator = info.data.get("generator")
        if value == "shipped" and generator not in (None, "tiny-course"):
            raise ValueError(f"'shipped' fine-tunes the shipped tiny-course generator, not a "
                             f"{generator!r} one; use 'none' to train that from scratch")
        return value

    @property
    def checkpoint_interval(self) -> int:
        return self.checkpoint_every or max(1, self.steps // 20)


DEFAULT_NODE_POINTS = 50_000  # pirqa.io.copc.NODE_POINTS (a unit test keeps them equal)


class IndexParams(_Params):
    """Params of an ``index`` job: a committed LAS/LAZ survey written once as COPC, so that
    each structure's job reads only its bounds (``pirqa index``)."""

    node_points: int = Field(DEFAULT_NODE_POINTS, ge=100, le=1_000_000,
                             description="points an octree node keeps before its children "
                                         "take the rest (pirqa index --node-points)")


JobKind = Literal["project", "complete", "train", "index"]
JOB_KINDS: tuple[str, ...] = get_args(JobKind)
PARAMS: dict[str, type[_Params]] = dict(zip(JOB_KINDS, (ProjectParams, CompleteParams,
                                                        TrainParams, IndexParams), strict=True))
# the inputs each kind needs besides its params (the API refuses a job without them)
NEEDS_INPUTS: dict[str, tuple[str, ...]] = {"project": ("structure_id", "upload_id"),
                                           "complete": ("structure_id", "upload_id"),
                                           "train": (), "index": ("upload_id",)}


def _where(loc: tuple[Any, ...]) -> str:
    return ".".join(["params", *(str(p) for p in loc)])


def parse_params(kind: str, params: dict[str, Any] | None) -> Any:
    """The job's params as its kind's model; raise PirqaInputError naming the bad one.

    This is what a worker calls on the params stored with the job: the same model the API
    checked them with at submission.
    """
    model = PARAMS.get(kind)
    if model is None:
        raise PirqaInputError(f"unknown job kind {kind!r}; use one of {', '.join(JOB_KINDS)}",
                              source="kind")
    try:
        return model.model_validate(params or {})
    except ValidationError as exc:
        errors = exc.errors()
    # unknown names first (a misspelt name explains the rest), all of them in one message
    unknown = [e for e in errors if e.get("type") == "extra_forbidden"]
    if unknown:
        names = ", ".join(str(e["loc"][-1]) for e in unknown)
        raise PirqaInputError(f"unknown parameter(s) {names} for a {kind} job; use "
                              f"{', '.join(model.model_fields)}",
                              source=_where(tuple(unknown[0]["loc"])))
    first = errors[0]
    raise PirqaInputError(str(first.get("msg", "invalid")).removeprefix("Value error, "),
                          source=_where(tuple(first.get("loc", ()))))


def stored_params(params: BaseModel | None) -> dict[str, Any]:
    """The params a client set, as JSON values (defaults stay implicit: a job keeps the
    defaults of the code that runs it, and its stored params say what the client chose)."""
    if params is None:
        return {}
    return params.model_dump(mode="json", exclude_unset=True)
