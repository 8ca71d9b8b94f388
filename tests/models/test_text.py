import torch

from curate.models.text import TextConfig, TextEncoder, pad_embeddings


def _enc(seed=0):
    return TextEncoder.from_config(TextConfig(max_length=32, seed=seed))


def test_tiny_encoder_deterministic_and_trimmed():
    a, b = _enc(), _enc()
    texts = ["pick up the red cube", "ouvrir le tiroir ✓", ""]
    ea, eb = a.encode(texts), b.encode(texts)
    assert [e.shape for e in ea] == [(len(t.encode()) + 1, 64) for t in texts]
    assert all(torch.equal(x, y) for x, y in zip(ea, eb))
    assert not torch.equal(_enc(seed=1).encode(texts[:1])[0], ea[0])
    # truncation at max_length
    assert a.encode(["x" * 100])[0].shape == (32, 64)


def test_matches_plain_transformers():
    enc = _enc()
    text = "stack the blocks"
    ids = torch.tensor([[b + 3 for b in text.encode()] + [1]])   # byte ids + </s>
    assert torch.equal(enc.tokenize([text])["input_ids"][0, :ids.shape[1]], ids[0])
    with torch.no_grad():
        ref = enc.model(input_ids=ids).last_hidden_state[0]
    got = enc.encode([text])[0]
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)


def test_pad_embeddings():
    x, lens = pad_embeddings([torch.ones(3, 4), torch.ones(6, 4)], 5)
    assert x.shape == (2, 5, 4) and lens.tolist() == [3, 5] and x[0, 3:].abs().sum() == 0


def test_from_pretrained_local_folder(tmp_path):
    enc = _enc()
    enc.model.save_pretrained(tmp_path / "umt5")
    enc.tokenizer.save_pretrained(tmp_path / "umt5" / "tokenizer")
    loaded = TextEncoder.from_pretrained(tmp_path / "umt5", dtype=torch.float32, max_length=32)
    texts = ["open the drawer", "wipe"]
    assert all(torch.equal(a, b) for a, b in zip(enc.encode(texts), loaded.encode(texts)))
