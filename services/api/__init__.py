"""The Pirqa HTTP API (FastAPI): ``create_app(settings)`` in :mod:`services.api.main`.

One domain package per resource (teams, auth, sites, structures, uploads, jobs, artifacts,
models), each with ``schemas`` (request/response bodies named by role), ``service`` (plain
functions with keyword-only arguments and the verbs get/list/create/update/delete) and
``routes`` (thin FastAPI routers). The ORM models live in :mod:`pirqa.db` rather than in each
package because the workers use the same tables without importing the API.
"""
