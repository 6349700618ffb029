"""probe_position_code.py's locality term: it starts as the model it wraps at beta = 0 and adds
-beta_h |p_i - p_j|^2 / sigma_h^2 to head h's ICA self-attention logits."""
import math

import torch

import model as M
import probe_position_code as P


def _pair(n=40, seed=0, b=1):
    g = torch.Generator().manual_seed(seed)
    size = torch.tensor([[640.0, 480.0]]).expand(b, 2)
    return {
        "kpts0": torch.rand(b, n, 2, generator=g) * size[:, None],
        "kpts1": torch.rand(b, n, 2, generator=g) * size[:, None],
        "size0": size, "size1": size,
        "desc0": torch.randn(b, n, 128, generator=g),
        "desc1": torch.randn(b, n, 128, generator=g),
    }


def _model():
    torch.manual_seed(0)
    m = M.MaKeGNN(M.Config())
    m.init_for_matching(cross_identity=24.0, self_identity=8.0)
    for mod in m.modules():  # nonzero residual branches, so the self-attention's output counts
        if isinstance(mod, M.Propagation):
            torch.nn.init.normal_(mod.mlp.lins[-1].weight, std=0.05)
    # and a nonzero keypoint encoding, so the encoder's inputs count
    torch.nn.init.normal_(m.kenc.lins[-1].weight, std=0.05)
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
    # two pairs in the batch, so each image's term must come from its own pair's positions;
    # n stays below torch.cdist's matrix-product path (n > 25), so the diagonal is exactly 0
    data = _pair(n=12, b=2)
    m(data)
    assert len(seen) == 2  # layer 0's self-attention on image 0, then on image 1
    for img, bias in enumerate(seen):
        for pair in range(2):
            p = M.normalize_keypoints(data[f"kpts{img}"], data[f"size{img}"])[pair]
            for i, j, h in ((3, 7, 2), (0, 11, 0), (5, 1, 3)):
                sigma = 16.0 * 2 ** h / (0.7 * 640)
                want = -0.5 * float((p[i] - p[j]).square().sum()) / sigma ** 2
                assert math.isclose(float(bias[pair, h, i, j]), want, rel_tol=1e-4, abs_tol=1e-6)
            assert float(bias[pair, 1, 4, 4]) == 0.0


def _with_geometry(data, seed=1):
    g = torch.Generator().manual_seed(seed)
    b, n = data["kpts0"].shape[:2]
    out = dict(data)
    for i in (0, 1):
        out[f"kscale{i}"] = 2.0 + 30.0 * torch.rand(b, n, generator=g)
        out[f"kori{i}"] = 2 * math.pi * torch.rand(b, n, generator=g)
    return out


@torch.no_grad()
def test_scale_ori_branch_at_zero_is_the_wrapped_model():
    data = _with_geometry(_pair())
    base = _model()
    ref = base(data)["log_p"]
    P.add_scale_ori(base)
    assert base.cfg.encoder_scale_ori
    assert torch.equal(base(data)["log_p"], ref)
    torch.nn.init.normal_(base.kenc.geo.weight, std=0.5)
    moved = base(data)["log_p"]
    assert (moved - ref).abs().max() > 1e-3
    # the branch is the config's extra input columns: a model built with encoder_scale_ori and
    # the first layer [W, W_geo] computes the same function
    full = M.MaKeGNN(M.Config(encoder_scale_ori=True)).eval()
    state = {k.replace("kenc.base.", "kenc."): v for k, v in base.state_dict().items()
             if not k.startswith("kenc.geo.")}
    state["kenc.lins.0.weight"] = torch.cat([state["kenc.lins.0.weight"],
                                             base.kenc.geo.weight], dim=1)
    full.load_state_dict(state)
    assert torch.allclose(full(data)["log_p"], moved, atol=1e-5)
