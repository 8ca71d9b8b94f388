"""Files of a ``curate train`` run: checkpoints (save, find the latest, the optimizer state ↔
safetensors mapping), the step log (``log.jsonl`` rows and progress, ``log.csv``, ``loss.png``),
and the encoder copies next to the checkpoints. Shared with ``curate pretrain``."""
from __future__ import annotations

import csv
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from .. import atomic
from ..progress import note_checkpoint
from ..stage import StageError


def _optimizer_tensors(sd: dict) -> tuple[dict, dict]:
    """An index-keyed optimizer state dict → (tensors for safetensors, JSON scalars)."""
    import torch

    tensors, scalars = {}, {"param_groups": sd["param_groups"], "scalars": {}}
    for idx, st in sd["state"].items():
        for name, v in st.items():
            if torch.is_tensor(v):
                tensors[f"{idx}.{name}"] = v.detach().cpu().contiguous()
            else:
                scalars["scalars"][f"{idx}.{name}"] = v
    return tensors, scalars


def _optimizer_state(tensors: dict, scalars: dict) -> dict:
    """Inverse of :func:`_optimizer_tensors`."""
    state: dict = {}
    for src in (tensors, scalars["scalars"]):
        for k, v in src.items():
            idx, name = k.split(".", 1)
            state.setdefault(int(idx), {})[name] = v
    return {"state": state, "param_groups": scalars["param_groups"]}


def save_checkpoint(out: Path, model, opt_sd: dict, trainer_state: dict, keep: int, curate_meta: dict,
                    model_sd: dict | None = None, ema: dict | None = None) -> Path:
    """``opt_sd``: index-keyed optimizer state; ``model_sd`` replaces ``model.state_dict()``;
    ``ema``: the EMA shadow weights by parameter name (``ema.safetensors``)."""
    import torch
    from safetensors.torch import save_file

    from ..models.checkpoint import save_wvm  # why local: curate.models loads torch

    ck_dir = out / "checkpoints"
    final = ck_dir / f"step_{trainer_state['step']:07d}"
    with atomic.atomic_path(final) as tmp:
        save_wvm(model, tmp, metadata=curate_meta, state_dict=model_sd)
        ten, sc = _optimizer_tensors(opt_sd)
        save_file(ten, str(tmp / "optimizer.safetensors"))
        rng = {"torch_cpu": torch.get_rng_state()}
        if torch.cuda.is_available():
            rng["torch_cuda"] = torch.cuda.get_rng_state()
        save_file(rng, str(tmp / "rng.safetensors"))
        if ema is not None:
            save_file(ema, str(tmp / "ema.safetensors"))
        (tmp / "trainer.json").write_text(json.dumps({**trainer_state, "optimizer": sc}, indent=2, default=float))
        (tmp / "curate.json").write_text(json.dumps(curate_meta, indent=2))
    write_latest(out, trainer_state["step"], final)
    steps = sorted(ck_dir.glob("step_*"))
    for old in steps[:-max(int(keep), 1)]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def write_latest(out: Path, step: int, checkpoint: Path) -> None:
    """``latest.json`` names the checkpoint a rerun resumes from (and Ctrl-C's message says it)."""
    atomic.write_json(out / "latest.json", {"step": int(step), "path": f"checkpoints/{checkpoint.name}"})
    note_checkpoint(out, step)


def load_latest(out: Path):
    p = out / "latest.json"
    if not p.exists():
        return None
    ref = json.loads(p.read_text())
    d = out / ref["path"]
    return d if (d / "trainer.json").exists() else None


# ----------------------------------------------------------------------------- logs
def write_csv_and_plot(out: Path) -> Path | None:
    rows = read_log(out / "log.jsonl")
    if not rows:
        return None
    keys = list(rows[0])
    with atomic.atomic_path(out / "log.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except Exception:  # pragma: no cover
        return None
    st = np.array([r["step"] for r in rows])
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    for k, color in (("loss", "C0"), ("value_loss", "C3"), ("video_loss", "C2")):
        y = np.array([r.get(k, 0.0) for r in rows], float)  # (curate pretrain logs some of these)
        if np.all(y == 0):
            continue
        ax[0].plot(st, y, alpha=0.25, lw=0.8, color=color)
        w = max(1, len(y) // 50)
        sm = np.convolve(y, np.ones(w) / w, mode="valid")
        ax[0].plot(st[w - 1:], sm, label=f"{k} (moving avg {w})", color=color)
    ax[0].set_yscale("log")
    ax[0].set_xlabel("step")
    ax[0].legend()
    ax[0].set_title("training loss")
    ax[1].plot(st, [r["lr"] for r in rows])
    ax[1].set_title("learning rate")
    ax[1].set_xlabel("step")
    fig.tight_layout()
    with atomic.atomic_path(out / "loss.png") as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return out / "loss.png"


def read_log(path: Path) -> list[dict]:
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:  # a torn last line after a kill
            break
    return rows


def _truncate_log(path: Path, step: int) -> None:
    rows = [r for r in read_log(path) if r["step"] <= step]
    atomic.write_bytes(path, "".join(json.dumps(r) + "\n" for r in rows).encode())



def log_step(flog, bar, row: dict, quiet: bool, last_print: float, total: int, message) -> float:
    """Append ``row`` to the step log; advance the progress bar, or (no bar, not quiet) print
    ``message()`` at most every 10 s and at the last step. Returns the new last-print time."""
    flog.write(json.dumps(row) + "\n")
    flog.flush()
    if bar is not None:
        bar.update(1)
        bar.set_postfix(loss=f"{row['loss']:.4f}")
    elif not quiet and (time.monotonic() - last_print > 10 or row["step"] == total):
        last_print = time.monotonic()
        print(message(), file=sys.stderr, flush=True)
    return last_print


def _copy_encoders(enc_dirs: list[Path], out: Path) -> dict:
    """Copy the encoders (configs, small weights) and text table next to the checkpoints;
    several encode folders must share the VAE and text encoder, and their tables are merged."""
    from ..textstore import file_sha256, read_table, write_table  # why local: textstore loads torch

    first = enc_dirs[0]
    for e in enc_dirs[1:]:
        for sub, what in (("vae", "VAE"), ("text/encoder", "text encoder")):
            a, b = (json.loads((d / sub / "config.json").read_text()) for d in (first, e))
            if (a["weights_sha256"], a.get("vae_mode")) != (b["weights_sha256"], b.get("vae_mode")):
                raise StageError(f"{e} was encoded with another {what} than {first}: latents of both "
                                 f"cannot train one model")
    dst = out / "encoders"
    if not (dst / "vae" / "config.json").exists():
        with atomic.atomic_path(dst) as tmp:
            shutil.copytree(first / "vae", tmp / "vae")
            shutil.copytree(first / "text" / "encoder", tmp / "text_encoder")
            if len(enc_dirs) == 1:
                (tmp / "text").mkdir()
                shutil.copy2(first / "text" / "table.safetensors", tmp / "text" / "table.safetensors")
                shutil.copy2(first / "text" / "tasks.json", tmp / "text" / "tasks.json")
            else:  # same encoder, so a task_key names the same embedding in every table
                emb, tasks = {}, {}
                for e in enc_dirs:
                    emb.update(read_table(e / "text"))
                    tasks.update(json.loads((e / "text" / "tasks.json").read_text()))
                write_table(tmp / "text", emb, tasks)
    vae = json.loads((dst / "vae" / "config.json").read_text())
    txt = json.loads((dst / "text_encoder" / "config.json").read_text())
    # "vae" / "text_encoder": specs in the form curate score's loaders take (preset + weights path)
    vae_w = vae["weights_path"] if vae["weights"] == "external" else str((dst / "vae" / vae["weights"]).resolve())
    text_spec = {"preset": txt["preset"], "seed": txt["text_config"].get("seed", 0)}
    if txt["weights"] == "external":
        text_spec["path"] = txt["weights_path"]
    enc = [str(e.resolve()) for e in enc_dirs]
    return {"encode_dir": enc[0] if len(enc) == 1 else enc, "encoders_dir": "encoders",
            "vae": {"preset": vae["preset"], "path": vae_w, "dir": str((dst / "vae").resolve())},
            "vae_sha256": vae["weights_sha256"], "vae_mode": vae["vae_mode"],
            "text_encoder": {**text_spec, "dir": str((dst / "text_encoder").resolve())},
            "text_encoder_sha256": txt["weights_sha256"], "text_table": "encoders/text/table.safetensors",
            "text_table_sha256": file_sha256(dst / "text" / "table.safetensors")}


