"""No secret in logs: the record factory of pirqa.redact scrubs API keys, Bearer tokens and
presigned URLs' signatures from every record, whichever logger and handler."""

from __future__ import annotations

import logging
from datetime import timedelta

import pytest

from pirqa import redact
from pirqa.config import Settings
from pirqa.errors import PirqaInputError
from pirqa.storage import LocalStore

KEY = "pq_" + "Ab3_-x9Z" + "q" * 35


def s3_url() -> str:
    from minio import Minio

    client = Minio("127.0.0.1:9000", access_key="AKIAPIRQAEXAMPLE", secret_key="s" * 40,
                   secure=False, region="us-east-1")
    return client.presigned_get_object("pirqa", "teams/t/jobs/j/mcop.npz",
                                       expires=timedelta(seconds=300))


def test_keys_tokens_and_signatures_are_replaced() -> None:
    url = s3_url()
    signature = url.split("X-Amz-Signature=")[1]
    text = redact.redact(f"got {KEY}; Authorization: Bearer {KEY}; url {url}")
    assert KEY not in text and KEY[11:] not in text
    assert signature not in text and "AKIAPIRQAEXAMPLE" not in text
    assert KEY[:11] + redact.MARK in text  # the listing prefix still names the key
    assert "teams/t/jobs/j/mcop.npz" in text and "X-Amz-Expires=300" in text
    assert redact.redact("nothing secret here: 12 points") == "nothing secret here: 12 points"


def test_local_store_signatures_are_replaced(tmp_path) -> None:
    store = LocalStore(tmp_path, secret_key="k")
    url = store.presign_upload_part("teams/t/uploads/u/c.ply", "0" * 32, 3, 60, size=5)
    sig = url.split("sig=")[1]
    clean = redact.redact(f'127.0.0.1:5 - "PUT {url} HTTP/1.1" 200')
    assert sig not in clean and "sig=" + redact.MARK in clean and "part=3" in clean


def test_every_logger_is_redacted_once_installed(caplog) -> None:
    redact.install()
    redact.install()  # idempotent
    url = s3_url()
    with caplog.at_level(logging.DEBUG):
        # like uvicorn's access log: the secret is in the arguments, not the format
        logging.getLogger("uvicorn.access").info('%s - "%s %s HTTP/%s" %d', "10.0.0.1:5",
                                                 "GET", url, "1.1", 200)
        logging.getLogger("pirqa.anything").warning("header was %r", {"authorization":
                                                                      f"Bearer {KEY}"})
        logging.getLogger("celery.worker").error("task got key=%s", KEY)
    text = "\n".join(r.getMessage() for r in caplog.records) + caplog.text
    assert len(caplog.records) == 3
    assert KEY not in text and url.split("X-Amz-Signature=")[1] not in text
    assert text.count(redact.MARK) >= 5


def test_the_filter_cleans_records_made_elsewhere() -> None:
    record = logging.LogRecord("x", logging.INFO, __file__, 1, "key %s", (KEY,), None)
    assert redact.RedactingFilter().filter(record)
    assert KEY not in record.getMessage()


@pytest.mark.parametrize("ttl", [0, 3601, 86400])
def test_presigned_urls_must_expire_within_the_hour(tmp_path, ttl) -> None:
    with pytest.raises(PirqaInputError, match="PRESIGN_TTL_S|positive"):
        Settings.from_env({"PIRQA_PRESIGN_TTL_S": str(ttl)}, data_dir=tmp_path)
    assert Settings.from_env({"PIRQA_PRESIGN_TTL_S": "600"}, data_dir=tmp_path).presign_ttl_s == 600


def test_uvicorns_access_formatter_still_formats_a_redacted_line(tmp_path) -> None:
    """Issue 15: record.args = () made uvicorn's access formatter raise on every signed
    download (it unpacks record.args itself), and the access line was lost."""
    from uvicorn.logging import AccessFormatter

    signed = LocalStore(tmp_path, secret_key="k").presign_get("teams/t/jobs/j/mcop.npz", 60)
    record = logging.LogRecord("uvicorn.access", logging.INFO, __file__, 1,
                               '%s - "%s %s HTTP/%s" %d',
                               ("127.0.0.1:5", "GET", signed, "1.1", 200), None)
    redact.redact_record(record)
    line = AccessFormatter("%(client_addr)s - \"%(request_line)s\" %(status_code)s",
                           use_colors=False).format(record)
    assert "GET /v1/blobs/teams/t/jobs/j/mcop.npz" in line and "200" in line
    assert "sig=" + redact.MARK in line and signed.split("sig=")[1] not in line


def test_secrets_in_traceback_text_are_redacted() -> None:
    key = "pq_" + "A" * 43
    try:
        raise ValueError(f"refused {key}")
    except ValueError:
        import sys

        record = logging.LogRecord("x", logging.ERROR, __file__, 1, "failed", (),
                                   sys.exc_info())
    redact.redact_record(record)
    text = logging.Formatter().format(record)
    assert "ValueError: refused pq_AAAAAAAA" + redact.MARK in text and key not in text
