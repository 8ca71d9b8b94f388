"""Text encoder: umT5-XXL (``transformers.UMT5EncoderModel``) or a tiny random stand-in.

``TextEncoder.from_pretrained(dir, dtype=torch.bfloat16, device='cpu', max_length=512)``
    model + tokenizer from a local folder only (``local_files_only=True``; never the hub).
    The folder holds an HF ``UMT5EncoderModel`` (config.json + weights) and the
    ``google/umt5-xxl`` tokenizer files (a ``tokenizer/`` sub-folder is also accepted).
``TextEncoder.from_config(TextConfig)``  tiny random umT5 (seeded) + a byte-level tokenizer
    built in code: needs no downloaded files; deterministic for a seed.
``TextEncoder.from_preset(name, path=None)``  'umt5-xxl' (needs path) | 'text-tiny'.
``encoder.encode(texts) -> list[Tensor[L_i, D]]``  fp32 on CPU, trimmed to the true token
    count (incl. the closing </s>); ``pad_embeddings(list, text_len)`` -> ([B, text_len, D], lens).

Tokenisation follows Wan: ``max_length=512``, padding to max_length, truncation, then the
encoder runs with the attention mask and the padded positions are dropped.
Note: the official Wan file ``models_t5_umt5-xxl-enc-bf16.pth`` uses Wan's own T5 module
names and is NOT loaded here (use transformers-format umT5-XXL encoder weights). The mapping,
if someone needs it (unverified against the real file): ``token_embedding`` ->
``shared``/``encoder.embed_tokens``; ``blocks.N.norm1`` -> ``encoder.block.N.layer.0.layer_norm``;
``blocks.N.attn.{q,k,v,o}`` -> ``encoder.block.N.layer.0.SelfAttention.{q,k,v,o}``;
``blocks.N.pos_embedding.embedding`` -> ``...layer.0.SelfAttention.relative_attention_bias``
(umT5: one per block); ``blocks.N.norm2`` -> ``...layer.1.layer_norm``; ``blocks.N.ffn.gate.0``
/ ``fc1`` / ``fc2`` -> ``...layer.1.DenseReluDense.wi_0`` / ``wi_1`` / ``wo``; ``norm`` ->
``encoder.final_layer_norm``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch


@dataclass
class TextConfig:
    kind: str = "tiny"            # 'tiny' (random, built in code) | 'umt5' (local folder)
    d_model: int = 64
    d_kv: int = 16
    d_ff: int = 128
    num_layers: int = 2
    num_heads: int = 4
    max_length: int = 512
    seed: int = 0


TEXT_PRESETS = {
    "umt5-xxl": lambda: TextConfig(kind="umt5", d_model=4096, d_kv=64, d_ff=10240, num_layers=24, num_heads=64),
    "text-tiny": lambda: TextConfig(),
}

_SPECIALS = ["<pad>", "</s>", "<unk>"]


def _byte_chars() -> list:
    """The printable stand-in character for each byte 0..255 (the GPT-2 ByteLevel mapping)."""
    keep = list(range(33, 127)) + list(range(161, 173)) + list(range(174, 256))
    out, n = {}, 0
    for b in range(256):
        if b in keep:
            out[b] = chr(b)
        else:
            out[b] = chr(256 + n)
            n += 1
    return [out[b] for b in range(256)]


def byte_tokenizer(max_length: int = 512):
    """A deterministic byte-level tokenizer (259 ids: pad=0, </s>=1, unk=2, then 256 bytes)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast
    vocab = {t: i for i, t in enumerate(_SPECIALS)}
    for b, ch in enumerate(_byte_chars()):
        vocab[ch] = b + len(_SPECIALS)           # id = byte value + 3
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[], unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    tok.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", 1)])
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", eos_token="</s>",
                                   unk_token="<unk>", model_max_length=max_length)


class TextEncoder:
    def __init__(self, model, tokenizer, max_length: int = 512):
        self.model = model.eval()
        self.tokenizer = tokenizer
        self.max_length = max_length

    @property
    def dim(self) -> int:
        return self.model.config.d_model

    @classmethod
    def from_config(cls, cfg: TextConfig) -> "TextEncoder":
        from transformers import UMT5Config, UMT5EncoderModel
        tok = byte_tokenizer(cfg.max_length)
        mcfg = UMT5Config(vocab_size=len(tok), d_model=cfg.d_model, d_kv=cfg.d_kv, d_ff=cfg.d_ff,
                          num_layers=cfg.num_layers, num_heads=cfg.num_heads, feed_forward_proj="gated-gelu",
                          relative_attention_num_buckets=32, dropout_rate=0.0, pad_token_id=0, eos_token_id=1)
        g = torch.random.fork_rng()
        with g:
            torch.manual_seed(cfg.seed)
            model = UMT5EncoderModel(mcfg)
        return cls(model, tok, cfg.max_length)

    @classmethod
    def from_pretrained(cls, path, dtype=torch.bfloat16, device="cpu", max_length: int = 512) -> "TextEncoder":
        from transformers import AutoTokenizer, UMT5EncoderModel
        path = Path(path)
        tok_dir = path / "tokenizer" if (path / "tokenizer").is_dir() else path
        tok = AutoTokenizer.from_pretrained(str(tok_dir), local_files_only=True)
        model = UMT5EncoderModel.from_pretrained(str(path), local_files_only=True, dtype=dtype).to(device)
        return cls(model, tok, max_length)

    @classmethod
    def from_preset(cls, name: str, path=None, **kw) -> "TextEncoder":
        cfg = TEXT_PRESETS[name]()
        if cfg.kind == "umt5":
            if path is None:
                raise ValueError(f"{name} needs a local folder (path=...)")
            return cls.from_pretrained(path, **kw)
        return cls.from_config(cfg)

    def tokenize(self, texts):
        return self.tokenizer(list(texts), max_length=self.max_length, padding="max_length",
                              truncation=True, return_tensors="pt", add_special_tokens=True)

    @torch.no_grad()
    def encode(self, texts) -> list:
        """list of str -> list of [L_i, D] fp32 CPU tensors (L_i = true token count)."""
        enc = self.tokenize(texts)
        dev = next(self.model.parameters()).device
        ids, mask = enc["input_ids"].to(dev), enc["attention_mask"].to(dev)
        hid = self.model(input_ids=ids, attention_mask=mask).last_hidden_state
        lens = mask.sum(1).tolist()
        return [hid[i, :n].float().cpu() for i, n in enumerate(lens)]


def pad_embeddings(embs: list, text_len: int):
    """list of [L_i, D] -> ([B, text_len, D] zero padded / truncated, lens [B])."""
    D = embs[0].shape[-1]
    out = torch.zeros(len(embs), text_len, D, dtype=embs[0].dtype)
    lens = []
    for i, e in enumerate(embs):
        n = min(e.shape[0], text_len)
        out[i, :n] = e[:n]
        lens.append(n)
    return out, torch.tensor(lens, dtype=torch.long)
