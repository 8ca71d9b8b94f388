"""A real S3 API on loopback for the object-store tests: moto's server (``moto[server]``, the test
extra), one per session, with credentials and endpoint in the standard environment variables.

The variables are set when this folder is collected — before any test starts Ray — so the Ray
workers (which inherit the environment of the raylet) reach the same endpoint.
"""
from __future__ import annotations

import atexit
import os
import shutil
import socket
import tempfile
import uuid
from pathlib import Path

import pytest

try:
    from moto.server import ThreadedMotoServer
    import s3fs  # noqa: F401
except ImportError as exc:  # CI installs both (scripts/install.sh --test)
    ThreadedMotoServer = None
    _MISSING = f"object-store tests need moto[server] and s3fs ({exc}); pip install 'curate[s3,test]'"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


PORT = _free_port()
ENDPOINT = f"http://127.0.0.1:{PORT}"
ENV = {"AWS_ACCESS_KEY_ID": "curate-test", "AWS_SECRET_ACCESS_KEY": "curate-test", "AWS_ENDPOINT_URL": ENDPOINT,
       "AWS_DEFAULT_REGION": "us-east-1"}
CACHE = tempfile.mkdtemp(prefix="curate-s3-cache-")  # the download cache of the driver and the Ray workers
atexit.register(shutil.rmtree, CACHE, ignore_errors=True)  # also when no test here ran
if ThreadedMotoServer is not None:
    os.environ.update(ENV, CURATE_CACHE=CACHE)
    os.environ.pop("AWS_ENDPOINT_URL_S3", None)
    os.environ.pop("AWS_PROFILE", None)


@pytest.fixture(scope="session")
def s3_server():
    if ThreadedMotoServer is None:
        pytest.skip(_MISSING)
    import logging

    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one line per request otherwise
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=PORT, verbose=False)
    server.start()
    try:
        yield ENDPOINT
    finally:
        server.stop()
        shutil.rmtree(CACHE, ignore_errors=True)


@pytest.fixture
def bucket(s3_server, tmp_path, monkeypatch):
    """A fresh bucket (``s3://<name>``) for one test; the driver's scratch folders under tmp_path."""
    import fsspec

    monkeypatch.setenv("CURATE_SCRATCH", str(tmp_path / "scratch"))
    name = f"b-{uuid.uuid4().hex[:12]}"
    fs = fsspec.filesystem("s3")
    fs.mkdir(name)
    fs.invalidate_cache()
    return f"s3://{name}"


def upload_tree(local: str | os.PathLike, uri: str) -> str:
    import fsspec.core

    fs, p = fsspec.core.url_to_fs(uri)
    local = Path(local)
    for f in sorted(local.rglob("*")):
        if f.is_file():
            fs.put_file(str(f), f"{p}/{f.relative_to(local).as_posix()}")
    fs.invalidate_cache()
    return uri


def download_tree(uri: str, local: str | os.PathLike) -> Path:
    import fsspec.core

    fs, p = fsspec.core.url_to_fs(uri)
    fs.invalidate_cache()
    local = Path(local)
    for k in fs.find(p):
        dest = local / k[len(p.rstrip("/")) + 1:]
        dest.parent.mkdir(parents=True, exist_ok=True)
        fs.get_file(k, str(dest))
    return local
