"""The Python client of the Pirqa API (README, "The Python client"); the demo, the benchmarks
and the tests use it. Job params follow the models of :mod:`pirqa.params`."""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx

from pirqa.errors import PirqaError


class ApiError(PirqaError):
    """The API answered with an error."""

    def __init__(self, status: int, message: str) -> None:
        self.status = status
        super().__init__(f"HTTP {status}: {message}")


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class PirqaClient:
    """Talk to a Pirqa API with one key."""

    def __init__(self, base_url: str, key: str, *, timeout: float = 60.0) -> None:
        self.http = httpx.Client(base_url=base_url.rstrip("/"), timeout=timeout,
                                 headers={"Authorization": f"Bearer {key}"})

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> PirqaClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _json(self, response: httpx.Response, *expected: int) -> Any:
        if response.status_code not in expected:
            try:
                message = response.json()["error"]["message"]
            except (ValueError, KeyError, TypeError):
                message = response.text[:500]
            raise ApiError(response.status_code, message)
        return response.json() if response.content else None

    def pages(self, path: str, **params: Any) -> Iterator[dict]:
        """Every item of a list endpoint (``/v1/jobs``, ``/v1/sites``, ...), page after page:
        each answer is ``{"items": [...], "total": N, "next": path or null}`` and the next
        request is its ``next`` link, until there is none. ``params`` are the list's filters
        (and ``limit``, the page size); ``None`` values are left out."""
        query = {k: v for k, v in params.items() if v is not None}
        url: str | None = str(httpx.URL(path).copy_merge_params(query))  # keeps path's query
        while url is not None:
            page = self._json(self.http.get(url), 200)
            yield from page["items"]
            url = page["next"]  # the link carries the filters, the limit and the offset

    def sites(self) -> list[dict]:
        return list(self.pages("/v1/sites"))

    def structures(self, site_id: str) -> list[dict]:
        return list(self.pages(f"/v1/sites/{site_id}/structures"))

    def uploads(self) -> list[dict]:
        return list(self.pages("/v1/uploads"))

    def jobs(self, *, state: str | None = None, kind: str | None = None,
             structure_id: str | None = None) -> list[dict]:
        """The team's jobs, newest first, optionally filtered."""
        return list(self.pages("/v1/jobs", state=state, kind=kind, structure_id=structure_id))

    def models(self, *, state: str | None = None) -> list[dict]:
        """The model versions the team can use, newest first."""
        return list(self.pages("/v1/models", state=state))

    def create_site(self, name: str, crs: str, **extra) -> dict:
        return self._json(self.http.post("/v1/sites", json={"name": name, "crs": crs, **extra}),
                          201)

    def site(self, site_id: str) -> dict:
        return self._json(self.http.get(f"/v1/sites/{site_id}"), 200)

    def create_structure(self, site_id: str, name: str, footprint: dict, **extra) -> dict:
        return self._json(self.http.post(f"/v1/sites/{site_id}/structures",
                                         json={"name": name, "footprint": footprint, **extra}),
                          201)

    def upload_file(self, path: str | Path,
                    progress: Callable[[int, int], None] | None = None) -> dict:
        """Upload a file in parts (create -> parts -> commit), reading one part at a time."""
        path = Path(path)
        size = path.stat().st_size
        up = self._json(self.http.post("/v1/uploads", json={
            "filename": path.name, "size_bytes": size, "sha256": _sha256_file(path)}), 201)
        part = int(up["part_size"])
        with open(path, "rb") as f:
            n = 1
            while chunk := f.read(part):
                for attempt in range(3):  # parts are retryable
                    try:
                        self._json(self.http.put(f"/v1/uploads/{up['id']}/parts/{n}",
                                                 content=chunk), 200)
                        break
                    except httpx.TransportError:
                        if attempt == 2:
                            raise
                        time.sleep(0.5 * (attempt + 1))
                if progress:
                    progress(min(n * part, size), size)
                n += 1
        return self._json(self.http.post(f"/v1/uploads/{up['id']}/commit"), 200)

    def submit_job(self, kind: str, structure_id: str, upload_id: str,
                   params: dict | None = None, *, idempotency_key: str | None = None) -> dict:
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        return self._json(self.http.post("/v1/jobs", headers=headers, json={
            "kind": kind, "structure_id": structure_id, "upload_id": upload_id,
            "params": params or {}}), 200, 202)

    def index_survey(self, site_id: str, upload_id: str, params: dict | None = None) -> dict:
        """Index the committed upload into COPC once, to be the site's survey when the job
        succeeds; return the upload's index job (the same one when it was indexed before, run
        again when it had failed)."""
        return self._json(self.http.post("/v1/jobs", json={
            "kind": "index", "site_id": site_id, "upload_id": upload_id,
            "params": params or {}}), 200, 202)

    def submit_site_jobs(self, site_id: str, kind: str, params: dict | None = None, *,
                         structure_ids: list[str] | None = None, **extra) -> list[dict]:
        """One ``kind`` job per listed structure of the site (every one without
        ``structure_ids``), on its survey; return the jobs."""
        body = {"kind": kind, "params": params or {}, **extra}
        if structure_ids is not None:
            body["structure_ids"] = structure_ids
        return self._json(self.http.post(f"/v1/sites/{site_id}/jobs", json=body), 202)["items"]

    def job(self, job_id: str) -> dict:
        return self._json(self.http.get(f"/v1/jobs/{job_id}"), 200)

    def wait_job(self, job_id: str, *, timeout: float = 1800.0, poll: float = 1.0,
                 on_update: Callable[[dict], None] | None = None) -> dict:
        """Poll until the job ends; return its final state."""
        deadline = time.monotonic() + timeout
        last = None
        while True:
            job = self.job(job_id)
            seen = (job["state"], job.get("stage"), round(job.get("progress") or 0, 2))
            if on_update and seen != last:
                on_update(job)
            last = seen
            if job["state"] in ("succeeded", "failed", "cancelled"):
                return job
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job['state']} after {timeout:.0f} s")
            time.sleep(poll)

    def artifacts(self, job_id: str) -> list[dict]:
        return list(self.pages(f"/v1/jobs/{job_id}/artifacts"))

    def download(self, artifact: dict, target: str | Path) -> Path:
        """Download one artifact through its short-lived URL."""
        target = Path(target)
        target.parent.mkdir(parents=True, exist_ok=True)
        url = artifact["url"]
        client = self.http if url.startswith("/") or url.startswith(str(self.http.base_url)) \
            else httpx.Client(timeout=self.http.timeout)
        with client.stream("GET", url, follow_redirects=True) as r:
            if r.status_code != 200:
                raise ApiError(r.status_code, f"download of {artifact['name']} failed")
            with open(target, "wb") as f:
                for block in r.iter_bytes(1 << 20):
                    f.write(block)
        return target
