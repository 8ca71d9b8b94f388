import torch

from curate.models.heads import bin_centres, hlgauss_decode, hlgauss_loss, hlgauss_targets, sample_tau


def test_hlgauss_targets():
    c = bin_centres(51)
    assert c[0] == 0 and c[-1] == 1 and torch.allclose(c[1], torch.tensor(0.02))
    v = torch.tensor([0.0, 5e-7, 0.5, 1 - 5e-7, 1.0, 0.3])
    p = hlgauss_targets(v)
    assert torch.allclose(p.sum(-1), torch.ones(6))
    assert p[0, 0] == 1 and p[1, 0] == 1 and p[3, -1] == 1 and p[4, -1] == 1   # snapped
    assert p[2].argmax() == 25 and 0.3 < p[2, 25] < 0.5                        # sigma = 1 bin
    torch.testing.assert_close(hlgauss_decode(torch.log(p[2:3] + 1e-30)), torch.tensor([0.5]), atol=1e-5, rtol=0)
    # soft CE is minimised (= target entropy) by logits = log p
    ent = -(p[5] * p[5].clamp_min(1e-30).log()).sum()
    torch.testing.assert_close(hlgauss_loss(p[5:].clamp_min(1e-30).log(), v[5:]), ent)


def test_sample_tau_range():
    g = torch.Generator().manual_seed(0)
    for mode in ("uniform", "logit_normal"):
        t = sample_tau(1000, mode, generator=g)
        assert t.min() > 0 and t.max() < 1
