"""API fuzzing with schemathesis against the app's own OpenAPI schema, in-process (ASGI) on the
real PostgreSQL. Every route; each generated request is sent with a member, a viewer and an
operator key, with no key and with a garbage key; then come invalid bodies and queries, then
the path ids of real rows (with the key that owns them). Every answer must come without a 5xx
and conform to the schema (status code, content type, headers, body).

Examples per route are bounded (:data:`EXAMPLES`) so that the whole file takes a minute or two.
The app is its own instance with a failed-auth limiter that does not trip, so the garbage keys
exercise the 401 path; the 429 path has its own tests (test_api_security.py).
"""

from __future__ import annotations

import re
from collections import Counter

import pytest
import schemathesis
from api_helpers import WALL_FOOTPRINT, make_app, upload_bytes
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from pirqa import jobs
from pirqa.db import make_sessionmaker
from pirqa.storage import artifact_key

pytestmark = pytest.mark.integration

EXAMPLES = 6
CHECKS = [status_code_conformance, content_type_conformance, response_headers_conformance,
          response_schema_conformance]
GARBAGE = "pq_" + "0" * 43
PARAM = re.compile(r"\{(\w+)\}")
# routes whose real ids would spend the fixture's rows (the member key itself, the site)
KEEP_IDS_OUT = {("post", "/v1/keys/{key_id}/revoke"), ("post", "/v1/keys/{key_id}/rotate"),
                ("post", "/v1/teams/{team_id}/keys/{key_id}/revoke")}
STATUSES: Counter[tuple[str, int]] = Counter()


@pytest.fixture(scope="module")
def fuzz_app(api_settings, local_store, pg_engine):
    # the job event stream ends after its first look (a fuzzer reads whole answers)
    return make_app(api_settings.replace(auth_fail_burst=10**9, auth_fail_per_minute=10**6,
                                         events_max_s=0.01),
                    local_store, pg_engine)


@pytest.fixture(scope="module")
def world(fuzz_app, make_team, pg_engine, local_store):
    """A team with one of every row, so that generated requests can reach real ones."""
    team = make_team()
    client = TestClient(fuzz_app)
    h = team.auth()
    site = client.post("/v1/sites", headers=h, json={"name": "s", "crs": "EPSG:32719"}).json()
    st = client.post(f"/v1/sites/{site['id']}/structures", headers=h,
                     json={"name": "w", "footprint": WALL_FOOTPRINT}).json()
    up = upload_bytes(client, h, b"ply\nformat ascii 1.0\n" * 3)
    job = client.post("/v1/jobs", headers=h, json={
        "kind": "project", "structure_id": st["id"], "upload_id": up["id"]}).json()
    key = artifact_key(team.id, job["id"], "preview.png")
    local_store.put_bytes(key, b"png", content_type="image/png")
    from services.api.models import service as models

    with make_sessionmaker(pg_engine)() as s:
        jobs.put_artifact(s, job_id=job["id"], name="preview.png", key=key,
                          content_type="image/png", size_bytes=3)
        model = models.create(s, team_id=team.id, name="walls")
    hook = client.post("/v1/webhooks", headers=h, json={"url": "http://127.0.0.1:9/h"}).json()
    ids = {"site_id": site["id"], "structure_id": st["id"], "upload_id": up["id"], "n": 1,
           "webhook_id": hook["id"],
           "job_id": job["id"], "name": "preview.png", "model_id": model.id,
           "team_id": team.id, "key_id": client.get("/v1/me", headers=h).json()["key"]["id"]}
    return team, ids


@pytest.fixture(scope="module")
def api_schema(fuzz_app):
    return schemathesis.openapi.from_asgi("/openapi.json", fuzz_app)


def _send(case, headers):
    # the caller is ours to choose: drop any Authorization the generator made up
    case.headers = {k: v for k, v in (case.headers or {}).items()
                    if k.lower() != "authorization"}
    response = case.call(headers=headers)
    STATUSES[(case.operation.label, response.status_code)] += 1
    assert response.status_code < 500, (case.operation.label, response.status_code,
                                        response.text[:500])
    case.validate_response(response, checks=CHECKS, headers=headers)
    return response


def _run(strategy, callers, examples):
    @settings(max_examples=examples, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(case=strategy)
    def check(case):
        for headers in callers:
            _send(case, headers)

    check()


def test_api_conforms_to_its_schema(api_schema, world) -> None:
    team, ids = world
    callers = [team.auth("member"), team.auth("viewer"), team.auth("operator"), {},
               {"Authorization": f"Bearer {GARBAGE}"}]
    failures = []
    operations = [r.ok() for r in api_schema.get_all_operations()]
    assert len(operations) >= 30
    for op in operations:
        method, path = op.method.lower(), op.path
        # the institution's routes answer operators only; the others, the team's members
        owner = callers[2:3] if path.startswith(("/v1/teams", "/v1/audit")) else callers[:1]
        runs = [(op.as_strategy(), callers, EXAMPLES)]
        if len(op.body) or len(op.query):
            # invalid bodies and queries (a path id is any string: it has no invalid form)
            runs.append((op.as_strategy(GenerationMode.NEGATIVE), owner, EXAMPLES))
        if PARAM.search(path) and method != "delete" and (method, path) not in KEEP_IDS_OUT:
            # the same requests on the team's real rows reach past the lookups
            real = {k: ids[k] for k in PARAM.findall(path)}
            runs.append((op.as_strategy(path_parameters=real), owner, EXAMPLES))
        for strategy, who, examples in runs:
            try:
                _run(strategy, who, examples)
            except (Exception, BaseExceptionGroup) as exc:  # collect them all, then fail
                failures.append(f"{op.label}: {exc}")
    assert not failures, "\n\n".join(failures)
    # each operation was exercised, and not only its 401s
    labels = {op.label for op in operations}
    assert labels <= {label for label, _ in STATUSES}
    beyond_auth = {label for (label, code) in STATUSES if code not in (401, 403)}
    assert len(beyond_auth) >= len(labels) - 2, labels - beyond_auth
    assert sum(STATUSES.values()) >= 5 * EXAMPLES * len(labels) // 2
    codes = Counter()
    for (_, code), n in STATUSES.items():
        codes[code] += n
    print("fuzzed responses by status:", dict(sorted(codes.items())))
    assert sum(n for c, n in codes.items() if c < 300) >= len(labels)


# ------------------------------------------------------------- regressions of what it found


def test_offsets_past_the_database_range_are_422(fuzz_app, world) -> None:
    """Found by the fuzzer: offset=2**63 reached PostgreSQL (bigint out of range, a 500)."""
    team, ids = world
    client = TestClient(fuzz_app)
    lists = ["/v1/sites", f"/v1/sites/{ids['site_id']}/structures", "/v1/uploads",
             "/v1/jobs", "/v1/models"]
    for path in lists:
        r = client.get(path, headers=team.auth(), params={"offset": 2**63})
        assert r.status_code == 422, (path, r.text)
        assert "offset" in r.json()["error"]["message"]
        assert client.get(path, headers=team.auth(),
                          params={"offset": 10**9}).status_code == 200
    r = client.get("/v1/audit", headers=team.auth("operator"), params={"offset": 2**63})
    assert r.status_code == 422


def test_a_body_that_does_not_parse_is_a_documented_400(fuzz_app, world) -> None:
    """Found by the fuzzer: bytes that are not JSON got a 400 the schema did not list."""
    team, ids = world
    client = TestClient(fuzz_app)
    r = client.post("/v1/sites", headers={**team.auth(), "Content-Type": "application/json"},
                    content=b"\xa1Ag4\x05\x1d\xff")
    assert r.status_code in (400, 422), r.text
    assert r.json()["error"]["message"]
    spec = client.get("/openapi.json").json()
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            if path != "/healthz":
                assert {"400", "401", "429"} <= set(op["responses"]), (method, path)


# ------------------------------------------- NUL and NaN in the generated requests (issue 15)


def _poison(value, *, nul: bool):
    """A copy of ``value`` with NUL in every string, or NaN for every number."""
    if isinstance(value, str):
        return value + "\x00" if nul else value
    if isinstance(value, bool) or value is None:
        return value
    if isinstance(value, int | float):
        return value if nul else float("nan")
    if isinstance(value, dict):
        return {k: _poison(v, nul=nul) for k, v in value.items()}
    if isinstance(value, list):
        return [_poison(v, nul=nul) for v in value]
    return value


def _nul_params(params):
    """Path or query parameters with a NUL in each value (on the wire they are all text)."""
    return {k: f"{v}\x00" for k, v in params.items()} if params else params


def _has_number(value) -> bool:
    if isinstance(value, dict):
        return any(_has_number(v) for v in value.values())
    if isinstance(value, list):
        return any(_has_number(v) for v in value)
    return isinstance(value, int | float) and not isinstance(value, bool)


def _has_string(value) -> bool:
    if isinstance(value, dict):
        return any(_has_string(v) for v in value.values())
    if isinstance(value, list):
        return any(_has_string(v) for v in value)
    return isinstance(value, str)


def test_nul_and_nan_anywhere_are_never_a_5xx(api_schema, world, fuzz_app) -> None:
    """Every route on PostgreSQL, with a NUL added to each path id, query value and body
    string, or NaN in place of each body number: a 422 naming the place, never a 5xx (a NUL
    in an id was a 500 with the connection reset, NaN in job params a 500)."""
    import copy
    import json

    team, _ids = world
    client = TestClient(fuzz_app)
    seen: Counter[int] = Counter()
    failures = []

    def send(case, headers, label) -> int:
        case.headers = {}
        response = case.call(headers=headers)
        seen[response.status_code] += 1
        assert response.status_code < 500, (label, response.text[:300])
        return response.status_code

    def checker(op, headers):
        @settings(max_examples=3, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(case=op.as_strategy())
        def check(case):
            path, query, body = (copy.deepcopy(case.path_parameters), copy.deepcopy(case.query),
                                 copy.deepcopy(case.body))
            json_body = isinstance(body, dict | list)
            if path or query or (json_body and _has_string(body)):
                case.path_parameters = _nul_params(path)
                case.query = _nul_params(query)
                case.body = _poison(body, nul=True) if json_body else body
                assert send(case, headers, op.label) == 422, op.label
            if json_body and _has_number(body):
                # the client refuses to write NaN: send the bytes Python's json writes
                case.path_parameters, case.query = path, query
                raw = json.dumps(_poison(body, nul=False)).encode()
                r = client.request(op.method.upper(), case.formatted_path, params=query,
                                   content=raw, headers={**headers,
                                                         "Content-Type": "application/json"})
                seen[r.status_code] += 1
                assert r.status_code == 422, (op.label, r.status_code, r.text[:300])

        return check

    for op in [r.ok() for r in api_schema.get_all_operations()]:
        operator = op.path.startswith(("/v1/teams", "/v1/audit"))
        check = checker(op, team.auth("operator" if operator else "member"))
        try:
            check()
        except (Exception, BaseExceptionGroup) as exc:
            failures.append(f"{op.label}: {exc}")
    assert not failures, "\n\n".join(failures)
    print("poisoned responses by status:", dict(sorted(seen.items())))
    assert seen[422] > 30
