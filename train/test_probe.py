"""probe_position_code.py's locality term: it starts as the model it wraps at beta = 0 and adds
-beta_h |p_i - p_j|^2 / sigma_h^2 to head h's ICA self-attention logits."""
import math

import torch

import model as M
import probe_position_code as P


def _pair(n=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    size = torch.tensor([[640.0, 480.0]])
    return {
        "kpts0": torch.rand(1, n, 2, generator=g) * size,
        "kpts1": torch.rand(1, n, 2, generator=g) * size,
        "size0": size, "size1": size,
        "desc0": torch.randn(1, n, 128, generator=g),
        "desc1": torch.randn(1, n, 128, generator=g),
    }


def _model():
    torch.manual_seed(0)
    m = M.MaKeGNN(M.Config())
    m.init_for_matching(cross_identity=24.0, self_identity=8.0)
    for mod in m.modules():  # nonzero residual branches, so the self-attention's output counts
        if isinstance(mod, M.Propagation):
            torch.nn.init.normal_(mod.mlp.lins[-1].weight, std=0.05)
    return m.eval()


@torch.no_grad()
def test_local_term_at_zero_is_the_wrapped_model():
    data = _pair()
    base = _model()
    ref = base(data)["log_p"]
    P.add_local(base, 0.0)
    assert torch.equal(base(data)["log_p"], ref)
    for layer in base.ica:
        layer.self_attn.attn.beta.fill_(0.5)
    assert (base(data)["log_p"] - ref).abs().max() > 1e-3


@torch.no_grad()
def test_local_term_adds_the_gaussian_logit():
    m = _model()
    P.add_local(m, 0.5)
    seen = []
    att = m.ica[0].self_attn.attn
    base_forward = att.base.forward

    def spy(x, y, w, bias=None):
        seen.append(bias)
        return base_forward(x, y, w, bias=bias)

    att.base.forward = spy
    data = _pair(n=12)
    m(data)
    p0 = M.normalize_keypoints(data["kpts0"], data["size0"])[0]
    i, j, h = 3, 7, 2
    sigma = 16.0 * 2 ** h / (0.7 * 640)
    want = -0.5 * float((p0[i] - p0[j]).square().sum()) / sigma ** 2
    assert math.isclose(float(seen[0][0, h, i, j]), want, rel_tol=1e-4, abs_tol=1e-6)
    assert float(seen[0][0, h, i, i]) == 0.0
