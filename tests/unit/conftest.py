import sys
from pathlib import Path

# hand-made shapes (tests/unit/shapes.py) importable as `shapes`
sys.path.insert(0, str(Path(__file__).parent))


def embedded_api(tmp_path: Path, **settings):
    """The API on the embedded default (SQLite, local store) with a member's key: yields
    (app, client, auth headers, team id); ``settings`` override the defaults."""
    from fastapi.testclient import TestClient

    from pirqa.commands.admin import create_key, create_team
    from pirqa.config import Settings
    from pirqa.db import init_db
    from services.api.main import create_app

    config = Settings.from_env({}, data_dir=tmp_path, **settings)
    init_db(config.database_url)
    app = create_app(config)
    team_id, name = create_team(config.database_url, "web")
    key = create_key(config.database_url, team=name, role="member")[1]
    with TestClient(app) as client:
        yield app, client, {"Authorization": f"Bearer {key}"}, team_id
    app.state.engine.dispose()


def finished_job(app, team_id: str) -> str:
    """A job of the team ended (succeeded) through pirqa.jobs, as a worker ends it."""
    from pirqa import jobs
    from pirqa.db import make_sessionmaker

    with make_sessionmaker(app.state.engine)() as s:
        job = jobs.create_job(s, team_id=team_id, kind="train", params={})
        jobs.start_attempt(s, job.id, task_id=None)
        jobs.succeed(s, job.id)
        return job.id
