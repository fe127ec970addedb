"""Model versions over HTTP on PostgreSQL: listing, promotion refused without a checkpoint or
an evaluation, rollback, the institution's shared model managed by its operators only, and
every change in the audit log."""

from __future__ import annotations

import io
import uuid

import pytest
import torch
from api_helpers import make_app
from fastapi.testclient import TestClient

from pirqa import jobs, versions
from pirqa.db import make_sessionmaker

pytestmark = pytest.mark.integration


def _checkpoint(seed: int) -> bytes:
    buf = io.BytesIO()
    torch.save({"kind": "pirqa-generator", "w": torch.full((3,), float(seed))}, buf)
    return buf.getvalue()


def _evaluated(pg_engine, store, owner: str | None, job_team: str, *, promote: bool,
               seed: int, settle: bool = True):
    """A version as the trainer leaves it: trained, evaluated by the gate, settled."""
    with make_sessionmaker(pg_engine)() as s:
        job = jobs.create_job(s, team_id=job_team, kind="train")
        row = versions.start_training(s, owner=owner, name="pirqa-tiny", parent_id=None,
                                      manifest={"images": []}, job_id=job.id)
        data = _checkpoint(seed)
        key = f"{'shared/' if owner is None else f'teams/{owner}/'}models/{row.id}/generator.pt"
        store.put_bytes(key, data)
        versions.record_evaluation(s, row.id, metrics={"gate": {"promote": promote,
                                                                "reason": "test"}},
                                   manifest={}, checkpoint_key=key,
                                   checkpoint_sha256=versions.sha256_bytes(data),
                                   checkpoint_bytes=len(data))
        if settle:
            versions.settle(s, row.id, read=store.get_bytes)
        return row.id


def test_models_list_promote_retire_rollback(client, make_team, pg_engine, local_store) -> None:
    from services.api.models import service as models

    team = make_team()
    with make_sessionmaker(pg_engine)() as s:
        bare = models.create(s, team_id=team.id, name="walls", metrics={"psnr": 22.5},
                             manifest={"config": "tiny"})
    v1 = _evaluated(pg_engine, local_store, team.id, team.id, promote=True, seed=1)
    v2 = _evaluated(pg_engine, local_store, team.id, team.id, promote=False, seed=2)
    listed = {m["id"] for m in client.get("/v1/models",
                                          headers=team.auth("viewer")).json()["items"]}
    assert {bare.id, v1, v2} <= listed
    got = client.get(f"/v1/models/{v2}", headers=team.auth("viewer")).json()
    assert got["state"] == "rejected" and got["metrics"]["gate"]["promote"] is False
    assert [m["id"] for m in client.get("/v1/models?state=active",
                                        headers=team.auth()).json()["items"]
            if m["team_id"]] == [v1]
    # members cannot promote; nobody promotes a version without evaluation or checkpoint
    assert client.post(f"/v1/models/{v1}/promote", headers=team.auth("member")
                       ).status_code == 403
    r = client.post(f"/v1/models/{bare.id}/promote", headers=team.auth("operator"))
    assert r.status_code == 409 and "no evaluation" in r.json()["error"]["message"]
    r = client.post(f"/v1/models/{v2}/promote", headers=team.auth("operator"))
    assert r.status_code == 409 and "gate rejected" in r.json()["error"]["message"]
    # a newer good version, then a rollback to v1
    v3 = _evaluated(pg_engine, local_store, team.id, team.id, promote=True, seed=3)
    assert client.get(f"/v1/models/{v1}", headers=team.auth()).json()["state"] == "retired"
    r = client.post(f"/v1/models/{v1}/promote", headers=team.auth("operator"))
    assert r.status_code == 200 and r.json()["state"] == "active"
    assert client.get(f"/v1/models/{v3}", headers=team.auth()).json()["state"] == "retired"
    events = client.get(f"/v1/audit?target_id={v1}",
                        headers=team.auth("operator")).json()["items"]
    assert [e["action"] for e in events][:1] == ["model.rollback"]
    assert events[0]["details"]["replaced"] == v3
    # a retired version whose checkpoint was replaced behind its back is refused
    local_store.put_bytes(f"teams/{team.id}/models/{v3}/generator.pt", _checkpoint(30))
    r = client.post(f"/v1/models/{v3}/promote", headers=team.auth("operator"))
    assert r.status_code == 409 and "checksum" in r.json()["error"]["message"]
    assert client.post(f"/v1/models/{v1}/retire", headers=team.auth("operator")
                       ).json()["state"] == "retired"
    assert all(m["team_id"] is None for m in client.get(
        "/v1/models?state=active", headers=team.auth()).json()["items"])


def test_only_institution_operators_manage_the_shared_model(make_team, pg_engine, local_store,
                                                            api_settings) -> None:
    institution, other = make_team(), make_team()
    app = make_app(api_settings.replace(institution_team=institution.id), local_store,
                   pg_engine)
    shared = _evaluated(pg_engine, local_store, None, institution.id, promote=True,
                        seed=uuid.uuid4().int % 1000, settle=False)
    with TestClient(app) as client:
        for action in ("promote", "retire"):
            r = client.post(f"/v1/models/{shared}/{action}", headers=other.auth("operator"))
            assert r.status_code == 403 and "institution" in r.json()["error"]["message"]
        r = client.post(f"/v1/models/{shared}/promote", headers=institution.auth("operator"))
        assert r.status_code == 200 and r.json()["state"] == "active"
        assert client.post(f"/v1/models/{shared}/retire", headers=institution.auth("member")
                           ).status_code == 403
        r = client.post(f"/v1/models/{shared}/retire", headers=institution.auth("operator"))
        assert r.status_code == 200 and r.json()["state"] == "retired"


def test_training_params_are_checked_at_the_door(client, make_team, pg_engine,
                                                 local_store) -> None:
    """A training that names a version it cannot fine-tune, or too few gate cases, is a 422
    at submission naming the field (it used to be a 202 and a failure in the worker)."""
    from services.api.models import service as models

    team, other = make_team(), make_team()
    good = _evaluated(pg_engine, local_store, team.id, team.id, promote=True, seed=4)
    theirs = _evaluated(pg_engine, local_store, other.id, other.id, promote=True, seed=5)
    with make_sessionmaker(pg_engine)() as s:
        bare = models.create(s, team_id=team.id, name="pirqa-tiny").id

    def submit(params: dict):
        return client.post("/v1/jobs", headers=team.auth(),
                           json={"kind": "train", "params": params})

    for init_from, words in ((str(uuid.uuid4()), "does not exist"),
                             (theirs, "does not exist or is not this team's"),
                             (bare, "no usable checkpoint")):
        r = submit({"init_from": init_from, "steps": 2})
        assert r.status_code == 422, r.text
        message = r.json()["error"]["message"]
        assert message.startswith("params.init_from") and words in message
    r = submit({"scope": "shared", "steps": 2})  # the team has not opted in
    assert r.status_code == 422 and r.json()["error"]["message"].startswith("params.scope")
    r = submit({"eval_windows": 4, "steps": 2})
    assert r.status_code == 422 and "eval_windows" in r.text
    # a version the team can fine-tune is accepted (the job is queued), and so is the
    # model shipped with Pirqa
    r = submit({"init_from": good, "steps": 2})
    assert r.status_code == 202, r.text
    assert r.json()["params"]["init_from"] == good
    r = submit({"init_from": "shipped", "steps": 2})
    assert r.status_code == 202, r.text
