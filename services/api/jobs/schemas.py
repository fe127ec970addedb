from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from pirqa.params import CompleteParams, IndexParams, JobKind, ProjectParams, TrainParams

Id = Annotated[str, Field(max_length=36)]


class _JobCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ProjectJobCreate(_JobCreate):
    """A projection: the structure's part of a committed upload, to an MCOP image."""

    kind: Literal["project"]
    structure_id: Id = Field(description="the structure whose footprint to cut out")
    upload_id: Id = Field(description="the committed cloud upload")
    params: ProjectParams = Field(default_factory=ProjectParams)


class CompleteJobCreate(_JobCreate):
    """A completion: project, inpaint, reproject, merge and mesh one structure."""

    kind: Literal["complete"]
    structure_id: Id = Field(description="the structure whose footprint to restore")
    upload_id: Id = Field(description="the committed cloud upload")
    model_version_id: Id | None = Field(default=None, description="default: the team's active "
                                                                  "model, else the shared one")
    params: CompleteParams = Field(default_factory=CompleteParams)


class TrainJobCreate(_JobCreate):
    """A training: fine-tune the team's (or the shared) model on its projections."""

    kind: Literal["train"]
    params: TrainParams = Field(default_factory=TrainParams)


class IndexJobCreate(_JobCreate):
    """An index: a committed LAS/LAZ survey written once as COPC (one index per upload: a
    second submission answers the first job, 200), made the survey of ``site_id``."""

    kind: Literal["index"]
    upload_id: Id = Field(description="the committed survey upload (LAS, LAZ or COPC)")
    site_id: Id | None = Field(default=None, description="the site whose survey it becomes: "
                               "POST /v1/sites/{id}/jobs reads each structure's bounds from it")
    params: IndexParams = Field(default_factory=IndexParams)


# one schema per job kind, told apart by ``kind`` (the OpenAPI schema shows each one's params)
JobCreate = Annotated[ProjectJobCreate | CompleteJobCreate | TrainJobCreate | IndexJobCreate,
                      Field(discriminator="kind")]

MAX_SITE_JOBS = 1000  # structures one POST /v1/sites/{id}/jobs may list


class _SiteJobsCreate(_JobCreate):
    structure_ids: list[Id] | None = Field(
        default=None, min_length=1, max_length=MAX_SITE_JOBS,
        description="the site's structures, one job each; default: every structure of the site")
    upload_id: Id | None = Field(default=None, description="the committed cloud upload; "
                                 "default: the site's survey (set by its index job)")


class SiteProjectJobsCreate(_SiteJobsCreate):
    """One projection per structure of the site, with the same params."""

    kind: Literal["project"]
    params: ProjectParams = Field(default_factory=ProjectParams)


class SiteCompleteJobsCreate(_SiteJobsCreate):
    """One completion per structure of the site, with the same params."""

    kind: Literal["complete"]
    model_version_id: Id | None = Field(default=None, description="default: the team's active "
                                                                  "model, else the shared one")
    params: CompleteParams = Field(default_factory=CompleteParams)


SiteJobsCreate = Annotated[SiteProjectJobsCreate | SiteCompleteJobsCreate,
                           Field(discriminator="kind")]


class JobPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: str
    team_id: str
    kind: JobKind
    state: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    stage: str | None
    progress: float = Field(ge=0, le=1)
    attempts: int
    max_attempts: int
    error: str | None = Field(description="what went wrong, as a sentence a user can act on")
    params: dict[str, Any] = Field(description="the params the client set (the others take "
                                               "their defaults)")
    structure_id: str | None
    upload_id: str | None
    model_version_id: str | None = Field(
        description="the model version the job asked for or, once a completion ran, used")
    result: dict[str, Any] | None = Field(
        default=None, description="what the finished job reports: a completion's model_ref "
                                  "(a version id, or shipped:<sha256 prefix>)")
    idempotency_key: str | None
    created_at: datetime
    enqueued_at: datetime | None
    started_at: datetime | None
    heartbeat_at: datetime | None
    finished_at: datetime | None
