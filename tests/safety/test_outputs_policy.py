"""curate.outputs and curate.paths without Ray: the lock's liveness rules, what --overwrite may
delete, what the manifest lists, and the tree walk that never leaves a source root."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time

import pytest

from curate import output_lock, outputs
from curate.paths import walk_inside
from tests.safety.helpers import dead_pid, live_process, snapshot, write_lock


def test_lock_excludes_a_second_writer_and_releases(tmp_path):
    with output_lock.OutputLock(tmp_path) as a:
        info = json.loads((tmp_path / "_lock.json").read_text())
        assert info["pid"] == os.getpid() and info["host"] == socket.gethostname() and info["start"]
        with pytest.raises(outputs.OutputRefused, match=f"pid {os.getpid()} on {socket.gethostname()}"):
            output_lock.OutputLock(tmp_path).acquire()
        assert a.info is not None
    assert not (tmp_path / "_lock.json").exists()


def test_live_other_host_and_fresh_torn_locks_are_respected(tmp_path):
    p = live_process()
    try:
        write_lock(tmp_path / "_lock.json", p.pid)
        with pytest.raises(outputs.OutputRefused, match=f"pid {p.pid}"):
            output_lock.OutputLock(tmp_path).acquire()
    finally:
        p.kill()
        p.wait()
    write_lock(tmp_path / "_lock.json", dead_pid(), host="another-host")  # cannot be checked: held
    with pytest.raises(outputs.OutputRefused, match="on another-host"):
        output_lock.OutputLock(tmp_path).acquire()
    (tmp_path / "_lock.json").write_text("")  # torn, but only just created: someone is writing it
    with pytest.raises(outputs.OutputRefused, match="a process that is writing it right now"):
        output_lock.OutputLock(tmp_path).acquire()
    old = os.path.getmtime(tmp_path / "_lock.json") - 60
    os.utime(tmp_path / "_lock.json", (old, old))  # torn long ago: a crash between create and write
    with output_lock.OutputLock(tmp_path):
        assert json.loads((tmp_path / "_lock.json").read_text())["pid"] == os.getpid()


def test_dead_zombie_and_reused_pids_are_stale(tmp_path):
    write_lock(tmp_path / "_lock.json", dead_pid())
    with output_lock.OutputLock(tmp_path):
        pass
    z = subprocess.Popen([sys.executable, "-c", "pass"])  # exits, not reaped yet: a zombie
    deadline = time.monotonic() + 30
    while output_lock._proc_start(z.pid) not in ("zombie", None) and time.monotonic() < deadline:
        time.sleep(0.01)
    write_lock(tmp_path / "_lock.json", z.pid)
    with output_lock.OutputLock(tmp_path):
        pass
    z.wait()
    info = write_lock(tmp_path / "_lock.json", os.getpid())
    info["start"] = "1"  # our pid, but another process's start time: the pid was reused
    (tmp_path / "_lock.json").write_text(json.dumps(info))
    with output_lock.OutputLock(tmp_path) as lk:
        assert lk.info["nonce"] != "other-run"


def test_release_never_removes_another_runs_lock(tmp_path):
    lk = output_lock.OutputLock(tmp_path).acquire()
    write_lock(tmp_path / "_lock.json", os.getpid())  # replaced behind our back (nonce other-run)
    lk.release()
    assert json.loads((tmp_path / "_lock.json").read_text())["nonce"] == "other-run"


def test_clear_listed_deletes_only_listed_files_inside_the_folder(tmp_path):
    out = tmp_path / "out"
    (out / "frames").mkdir(parents=True)
    (out / "frames" / "a.tar").write_text("curate")
    (out / "frames" / "user.txt").write_text("user")
    (out / "_ledger").mkdir()
    (out / "_ledger" / "u1.json").write_text(json.dumps({"result": {"outputs": ["frames/b.tar"]}}))
    (out / "frames" / "b.tar").write_text("curate, recorded in the ledger only")
    (out / "frames" / ".c.tar.tmp-1-abcd").write_text("temp")
    (tmp_path / "outside.txt").write_text("outside")
    os.symlink(tmp_path, out / "escape")
    man = {"stage": "ingest", "files": ["_manifest.json", "frames/a.tar", "../outside.txt", "/etc/hostname",
                                        "escape/outside.txt", "frames", "missing.parquet"]}
    (out / "_manifest.json").write_text(json.dumps(man))
    removed = outputs.clear_listed(out, man)
    assert sorted(removed) == ["_ledger/u1.json", "frames/a.tar", "frames/b.tar"]
    assert (tmp_path / "outside.txt").read_text() == "outside"
    assert sorted(snapshot(out)) == ["_manifest.json", "escape", "frames", "frames/user.txt"]


def test_a_manifest_without_a_file_list_stands_for_the_declared_outputs(tmp_path):
    (tmp_path / "frames").mkdir()
    (tmp_path / "frames" / "x.tar").write_text("x")
    (tmp_path / "user.txt").write_text("u")
    outputs.clear_listed(tmp_path, {"stage": "ingest"}, ["frames", "episodes.parquet"])
    assert sorted(snapshot(tmp_path)) == ["user.txt"]


def test_listing_leaves_out_foreign_files_the_run_did_not_touch(tmp_path):
    out = tmp_path / "o"
    (out / "frames").mkdir(parents=True)
    (out / "frames" / "user.txt").write_text("user, before the run")
    (out / "frames" / "old.tar").write_text("stale, unrecorded, rewritten by this run")
    (out / "_manifest.json").write_text(json.dumps({"stage": "ingest", "status": "partial", "files": []}))
    with outputs.open_output(out, "ingest", owned=("frames",)) as claim:
        assert claim.prior_files == ["_manifest.json"]
        from curate import atomic

        atomic.write_bytes(out / "frames" / "old.tar", b"new")
        atomic.write_bytes(out / "frames" / "new.tar", b"new")
        assert claim.listing() == ["_manifest.json", "frames/new.tar", "frames/old.tar"]
    assert not (out / "_lock.json").exists()


def test_a_new_folder_is_claimed_before_any_work(tmp_path):
    with outputs.open_output(tmp_path / "new", "score", config_hash="abc") as claim:
        assert json.loads((tmp_path / "new" / "_manifest.json").read_text()) == {
            "stage": "score", "status": "claimed", "config_hash": "abc", "files": ["_manifest.json"]}
        assert (tmp_path / "new" / "_lock.json").exists() and claim.prior_files == ["_manifest.json"]
    # a rerun of another configuration is refused without --overwrite, whatever the run got to
    with pytest.raises(outputs.OutputRefused, match="another configuration .* pass --overwrite"):
        outputs.preflight(tmp_path / "new", "score", [], overwrite=False, config_hash="def")


def test_inspect_refuses_what_curate_did_not_write(tmp_path):
    assert outputs.inspect_output(tmp_path / "absent", "score") is None
    (tmp_path / "e" / "_ledger").mkdir(parents=True)
    (tmp_path / "e" / "_ledger" / ".x.json.tmp-1-ab").write_text("{")
    assert outputs.inspect_output(tmp_path / "e", "score") is None  # only temporaries of a killed run
    (tmp_path / "f").write_text("a file")
    with pytest.raises(outputs.OutputRefused, match="exists and is not a folder"):
        outputs.inspect_output(tmp_path / "f", "score")
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "_manifest.json").write_text("{not json")
    with pytest.raises(outputs.OutputRefused, match="_manifest.json: not a curate manifest"):
        outputs.inspect_output(tmp_path / "m", "score")
    (tmp_path / "l").mkdir()
    os.symlink(tmp_path, tmp_path / "l" / "link")
    with pytest.raises(outputs.OutputRefused, match="holds 'link'"):
        outputs.inspect_output(tmp_path / "l", "score")


def test_walk_inside_follows_inside_links_once_and_reports_escapes(tmp_path):
    root = tmp_path / "root"
    (root / "data" / "real").mkdir(parents=True)
    (root / "data" / "real" / "f.parquet").write_text("f")
    os.symlink("real", root / "data" / "alias")  # inside: followed
    os.symlink("..", root / "data" / "loop")  # inside, a cycle: visited once
    (tmp_path / "secret").mkdir()
    (tmp_path / "secret" / "s.txt").write_text("s")
    os.symlink(tmp_path / "secret", root / "data" / "out_dir")
    os.symlink(tmp_path / "secret" / "s.txt", root / "data" / "out_file")
    os.symlink(root / "nowhere", root / "data" / "dangling")
    (root / "other").mkdir()
    (root / "other" / "x").write_text("x")
    files, escapes = walk_inside(root, tops=("data",))
    assert sorted(r for r, _ in files) == ["data/alias/f.parquet", "data/real/f.parquet"]
    assert {r for r, real in files} and all(real == str(root / "data" / "real" / "f.parquet") for _, real in files)
    assert sorted(r for r, _ in escapes) == ["data/dangling", "data/out_dir", "data/out_file"]
