from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, ConfigDict, Field


class SiteCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=200)
    crs: str = Field(min_length=1, max_length=2000,
                     description="the clouds' CRS: 'EPSG:32719', a WKT or a PROJ string")
    description: str | None = Field(default=None, max_length=10000)


class SiteUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str | None = Field(default=None, min_length=1, max_length=200)
    description: str | None = Field(default=None, max_length=10000)


class SitePublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: str
    team_id: str
    name: str
    crs: str
    crs_epsg: int | None
    description: str | None
    survey_upload_id: str | None = Field(
        description="the upload that is the site's survey (set when an index job submitted "
                    "with this site_id succeeds): POST /v1/sites/{id}/jobs reads each "
                    "structure's bounds from it")
    pending_survey_upload_id: str | None = Field(
        default=None,
        description="an upload whose index job was submitted for this site and has not "
                    "succeeded: it becomes survey_upload_id when that job succeeds; after a "
                    "failed index it stays here (and the survey as it was) until the index "
                    "is submitted again (which retries it) or another upload is indexed")
    created_at: datetime
    updated_at: datetime
