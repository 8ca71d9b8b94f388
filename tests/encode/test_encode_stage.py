"""EncodeStage on tiny ingested episodes (Ray local): shards, text table, encoders, resume."""
from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from curate.shards import LATENTS, decode_sample, iter_decoded, read_index, shard_paths
from curate.stage import run_stage
from curate.stages.encode import EncodeStage, window_pattern_rng
from curate.stages.ingest import task_key
from tests.encode._data import TASKS, encode_tiny, make_tiny_ingest, tiny_recipe


@pytest.fixture(scope="module")
def encoded(tmp_path_factory, ray_local):
    root = make_tiny_ingest(tmp_path_factory.mktemp("enc"))
    r, rep = encode_tiny(root)
    assert rep.exit_code == 0, rep.line()
    return root, r, rep


def _all(root):
    return [s for p in shard_paths(root / "encode") for s in iter_decoded(p)]


def _anchors(samples) -> dict:
    """episode_key -> its windows' anchors, sorted."""
    by_ep = {}
    for s in samples:
        by_ep.setdefault(s["meta"]["episode_key"], []).append(s["meta"]["anchor"])
    return {k: sorted(v) for k, v in by_ep.items()}


def test_shards_bounded_and_complete(encoded):
    root, r, rep = encoded
    idx = read_index(root / "encode")
    assert all(s["samples"] <= 7 for s in idx) and len(idx) >= 3
    samples = _all(root)
    assert len(samples) == sum(s["samples"] for s in idx) == rep.summary["windows"]
    keys = [s["key"] for s in samples]
    assert len(set(keys)) == len(keys) and all("." not in k for k in keys)
    # train pool only: 3 episodes of 9, 14 and 3 frames, stride 2 from frame 0 (encode.start_windows),
    # always ending at T-1
    assert _anchors(samples) == {
        "synth_000000": [0, 2, 4, 6, 8], "synth_000001": [0, 2, 4, 6, 8, 10, 12, 13], "synth_000002": [0, 2]}
    s = samples[0]
    assert s["cur"].shape == (48, 1, 2, 2) and s["fut"].shape == (48, 1, 2, 2)
    enc = pq.read_table(root / "encode" / "encoded.parquet").to_pylist()
    assert sum(e["windows"] for e in enc) == len(samples)


def test_values_patterns_deterministic(encoded):
    root, r, _ = encoded
    pats = set()
    for s in _all(root):
        m = s["meta"]
        T, t = m["T"], m["anchor"]
        prog = np.arange(T) / (T - 1)
        p = m["pattern"]
        pats.add(p)
        from curate.value.augment import choose_pattern, rewound_clip

        assert p == choose_pattern(window_pattern_rng(0, m["episode_key"], t), 0.5, 0.1)
        idx, v = rewound_clip(t, T, prog, p)
        assert m["clip"] == idx.tolist()
        assert np.allclose(m["values"], v, atol=1e-6) and np.allclose(s["values"].numpy(), v, atol=1e-6)
        assert m["task_key"] in {task_key(x) for x in TASKS} and m["label_source"] == "time"
    assert {"rising", "descending"} <= pats


def test_text_table_and_saved_encoders(encoded):
    from curate.models.text import TextEncoder, TEXT_PRESETS
    from curate.textstore import load_text_encoder, load_vae, read_table

    root, r, _ = encoded
    table = read_table(root / "encode" / "text", dtype=torch.bfloat16)
    assert set(table) == {task_key(t) for t in TASKS}  # all tasks of the catalog, eval pool included
    for k, task in json.loads((root / "encode" / "text" / "tasks.json").read_text()).items():
        assert table[k].dtype == torch.bfloat16 and table[k].shape == (len(task.encode()) + 1, 64)
    enc, info = load_text_encoder(root / "encode" / "text" / "encoder")
    ref = TextEncoder.from_config(TEXT_PRESETS["text-tiny"]())
    e1, e2 = enc.encode([TASKS[0]])[0], ref.encode([TASKS[0]])[0]
    assert torch.allclose(e1, e2) and torch.allclose(table[task_key(TASKS[0])].float(), e1, atol=0.05)
    # the saved VAE reproduces the stored latents exactly (up to the bf16 storage)
    vae, vinfo = load_vae(root / "encode" / "vae")
    assert vinfo["vae_mode"] == "window" and vinfo["weights"] == "model.safetensors"
    from curate.framestore import read_episode
    from curate.value.encoding import encode_windows

    s = next(x for x in _all(root) if x["meta"]["episode_key"] == "synth_000001")
    _, frames = read_episode(root / "ingest" / "frames", "synth-00000.tar", "synth_000001")
    cur, fut = encode_windows(vae, frames, [s["meta"]["anchor"]], [s["meta"]["pattern"]])
    assert torch.allclose(cur[0].bfloat16().float(), s["cur"]) and torch.allclose(fut[0].bfloat16().float(), s["fut"])
    man = json.loads((root / "encode" / "_manifest.json").read_text())
    assert man["inputs"]["vae"]["sha256"] == vinfo["weights_sha256"] and man["status"] == "done"
    assert man["inputs"]["text_encoder"]["sha256"] == info["weights_sha256"]


def test_readable_by_webdataset_and_ray_data(encoded, ray_local):
    import ray
    import webdataset as wds

    root, _, _ = encoded
    paths = [str(p) for p in shard_paths(root / "encode")]
    n = sum(s["samples"] for s in read_index(root / "encode"))
    got = list(wds.WebDataset(paths, shardshuffle=False))
    assert len(got) == n and {LATENTS, "json"} <= set(got[0])
    d = decode_sample(got[0])
    assert d["cur"].shape == (48, 1, 2, 2) and d["values"].shape == (5,)
    rows = ray.data.read_webdataset(paths, decoder=None).take_all()
    assert len(rows) == n
    row = rows[0]
    sample = {k.replace("_", ".") if k.startswith("latents") else k: v for k, v in row.items()}
    assert decode_sample({LATENTS: sample[LATENTS], "json": row["json"]})["cur"].shape == (48, 1, 2, 2)


def test_rerun_skips_and_config_change_refused(encoded):
    from curate.stage import StageError

    root, r, _ = encoded
    before = {p.name: p.read_bytes() for p in shard_paths(root / "encode")}
    rep = run_stage(EncodeStage(root / "encode", r, root / "ingest"))
    assert rep.units_skipped == rep.units_total and rep.exit_code == 0
    assert {p.name: p.read_bytes() for p in shard_paths(root / "encode")} == before
    r2 = tiny_recipe(root, window_stride=3)
    with pytest.raises(StageError):
        run_stage(EncodeStage(root / "encode", r2, root / "ingest"))


def test_progress_labels_and_unsuccessful(tmp_path, ray_local):
    """Labels from progress.parquet are mapped through source_index; failed episodes without
    labels are skipped."""
    from tests.helpers import make_ingested
    from tests.encode._data import smooth_episode

    eps = [{"frames": smooth_episode(10, 0), "task": TASKS[0], "source_fps": 4.0},  # step 2 source frames
           {"frames": smooth_episode(6, 1), "task": TASKS[1], "labels": {"success": False}}]
    make_ingested(tmp_path / "ingest", eps)
    cat = pq.read_table(tmp_path / "ingest" / "episodes.parquet")
    cat = cat.set_column(cat.schema.get_field_index("success"), "success", pa.array([None, False], pa.bool_()))
    pq.write_table(cat, tmp_path / "ingest" / "episodes.parquet")
    src = tmp_path / "src"
    src.mkdir()
    lab = np.linspace(0, 1, 20) ** 2  # 20 source frames, nonlinear
    pq.write_table(pa.table({"episode_index": [0] * 20, "frame_index": list(range(20)), "progress": lab}),
                   src / "progress.parquet")
    r = tiny_recipe(tmp_path)
    r["sources"][0]["progress_labels"] = "progress.parquet"
    rep = run_stage(EncodeStage(tmp_path / "encode", r, tmp_path / "ingest"))
    assert rep.exit_code == 0, rep.line()
    samples = _all(tmp_path)
    assert {s["meta"]["episode_key"] for s in samples} == {"synth_000000"}
    per_frame = lab[np.arange(10) * 2]
    from curate.value.augment import rewound_clip

    for s in samples:
        m = s["meta"]
        assert m["label_source"] == "progress_labels"
        assert np.allclose(m["values"], rewound_clip(m["anchor"], 10, per_frame, m["pattern"])[1], atol=1e-6)
    enc = {e["episode_key"]: e for e in pq.read_table(tmp_path / "encode" / "encoded.parquet").to_pylist()}
    assert enc["synth_000001"]["windows"] == 0 and "unsuccessful" in enc["synth_000001"]["skipped"]
    # a labels file outside the source root is never read (a path, a link or a bucket key)
    from curate.errors import PathEscapes
    from curate.stages.encode import progress_labels_path

    (tmp_path / "outside.parquet").write_bytes((src / "progress.parquet").read_bytes())
    (src / "link.parquet").symlink_to(tmp_path / "outside.parquet")
    for rel, root in (("../outside.parquet", str(src)), ("link.parquet", str(src)), ("/etc/x.parquet", str(src)),
                      ("../x.parquet", "s3://b/ds")):
        with pytest.raises(PathEscapes):
            progress_labels_path({"path": root, "progress_labels": rel})
    assert progress_labels_path({"path": "s3://b/ds", "progress_labels": "./p.parquet"}) == "s3://b/ds/p.parquet"


def test_samples_match_shard_schema(encoded):
    import jsonschema

    from curate.recipe import schema

    root, _, _ = encoded
    v = jsonschema.Draft202012Validator(schema("shard.schema.json"))
    for s in _all(root):
        v.validate(s["meta"])
    enc = jsonschema.Draft202012Validator(schema("encode.schema.json"))
    enc.validate(json.loads((root / "encode" / "vae" / "config.json").read_text()))
    enc.validate(json.loads((root / "encode" / "text" / "encoder" / "config.json").read_text()))


def test_augmented_copies(encoded, tmp_path):
    """encode.copies 2: every anchor once as recorded (the same windows as copies 1) and once
    from the episode translated by its copy's shift, with its own rewinding draw."""
    from curate.framestore import decode_frames, iter_samples
    from curate.stages.encode import copy_shift
    from curate.textstore import load_vae
    from curate.value.augment import choose_pattern, shift_frames
    from curate.value.encoding import encode_windows

    root, _, _ = encoded
    import shutil

    shutil.copytree(root / "ingest", tmp_path / "ingest")
    r, rep = encode_tiny(tmp_path, copies=2, shift=3)
    assert rep.exit_code == 0, rep.line()
    base = {s["key"]: s for s in _all(root)}
    aug = {s["key"]: s for s in _all(tmp_path)}
    plain = {k: s for k, s in aug.items() if "copy" not in s["meta"]}
    copies = {k: s for k, s in aug.items() if "copy" in s["meta"]}
    assert plain.keys() == base.keys() and len(copies) == len(base)
    for k, s in plain.items():
        assert torch.equal(s["cur"], base[k]["cur"]) and s["meta"] == base[k]["meta"]
    vae, _ = load_vae(tmp_path / "encode" / "vae")
    frames = {}
    for p in sorted((tmp_path / "ingest" / "frames").glob("*.tar")):
        for smp in iter_samples(p):
            frames[smp["__key__"]] = decode_frames(smp["frames.safetensors"])
    shifted = 0
    for k, s in copies.items():
        m = s["meta"]
        assert m["copy"] == 1 and k.endswith(m["pattern"][0] + "1")
        assert tuple(m["shift"]) == copy_shift(0, m["episode_key"], 1, 3) and max(map(abs, m["shift"])) <= 3
        assert m["pattern"] == choose_pattern(window_pattern_rng(0, m["episode_key"], m["anchor"], 1), 0.5, 0.1)
        cur, _ = encode_windows(vae, shift_frames(frames[m["episode_key"]], *m["shift"]), [m["anchor"]],
                                [m["pattern"]], "window")
        assert torch.allclose(s["cur"].float(), cur[0], atol=2e-2)  # bf16 storage, another batch shape
        if m["shift"] != [0, 0]:
            cur0, _ = encode_windows(vae, frames[m["episode_key"]], [m["anchor"]], [m["pattern"]], "window")
            assert not torch.allclose(cur0[0], cur[0], atol=5e-2)
            shifted += 1
    assert shifted > 0
    enc = pq.read_table(tmp_path / "encode" / "encoded.parquet").to_pylist()
    assert sum(e["windows"] for e in enc) == len(aug)


def test_copies_enter_the_config_hash_only_when_used(encoded):
    root, _, _ = encoded
    h = lambda **e: EncodeStage(root / "encode", tiny_recipe(root, **e), root / "ingest").config_hash()
    assert h() == h(copies=1, shift=7)  # outputs written before encode.copies existed keep their hash
    assert h(copies=2) != h() and h(copies=2, shift=2) != h(copies=2)


def test_start_windows_off_gives_the_earlier_windows_and_hash(encoded, tmp_path):
    """encode.start_windows false: anchors from h-1, as outputs written before the key (whose hash
    had no such key); pretraining windows never start before h-1."""
    root, _, _ = encoded
    stage = lambda **e: EncodeStage(root / "encode", tiny_recipe(root, **e), root / "ingest")
    old = stage(start_windows=False)
    assert "start_windows" not in old.config()["encode"] and old.config_hash() != stage().config_hash()
    r = tiny_recipe(root)
    r["encode"] = {**r["encode"], "purpose": "pretrain"}
    assert not EncodeStage(root / "encode", r, root / "ingest").start_windows
    make_tiny_ingest(tmp_path)
    _, rep = encode_tiny(tmp_path, start_windows=False)
    assert rep.exit_code == 0, rep.line()
    assert _anchors(_all(tmp_path)) == {
        "synth_000000": [3, 5, 7, 8], "synth_000001": [3, 5, 7, 9, 11, 13], "synth_000002": [2]}
