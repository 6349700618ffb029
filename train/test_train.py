"""train.py's loss terms: the mutual-NN-missed weighting of the correspondence terms."""
import torch

import train as T


def test_missed_by_mnn_marks_only_non_mutual_correspondences():
    # four unit descriptors in A, four in B; B's are A's permuted, except that B1 is closer to A0
    # than B0 is, so (0, 0) is not a mutual nearest neighbour pair
    a = torch.eye(4).unsqueeze(0)
    b = torch.eye(4).unsqueeze(0).clone()
    b[0, 1] = torch.tensor([0.9, 0.1, 0.0, 0.0])
    b[0, 1] /= b[0, 1].norm()
    b[0, 0] = torch.tensor([0.6, 0.0, 0.0, 0.8])
    gt0 = torch.tensor([[0, -1, 2, -2]])
    m = T.missed_by_mnn(a, b, gt0)
    assert m.tolist() == [[True, False, False, False]]


def test_missed_weight_scales_only_its_terms():
    torch.manual_seed(0)
    log_p = torch.log_softmax(torch.randn(1, 4, 4), 1)
    gt0 = torch.tensor([[0, 1, -1]])
    gt1 = torch.tensor([[0, 1, -1]])
    plain = T.match_loss(log_p, gt0, gt1)
    ones = T.match_loss(log_p, gt0, gt1, torch.ones(1, 3))
    assert torch.allclose(plain, ones)
    w = torch.tensor([[3.0, 1.0, 1.0]])
    weighted = T.match_loss(log_p, gt0, gt1, w)
    # the (0, 0) term's share of the mean over the two correspondences is counted 3 times
    assert torch.allclose(weighted - plain, -(2.0 * log_p[0, 0, 0]) / 2)


def _recipe_args(argv):
    import argparse
    ap = argparse.ArgumentParser()
    T.add_recipe_args(ap)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", default="paper")
    return ap.parse_args(argv)


def test_scale_ori_from_a_file_without_it_starts_as_the_file(tmp_path):
    import math

    import export
    import model as M
    torch.manual_seed(0)
    src = M.MaKeGNN(M.Config())
    src.init_for_matching(cross_identity=24.0)
    torch.nn.init.normal_(src.kenc.lins[-1].weight, std=0.05)  # a keypoint encoding that counts
    path = str(tmp_path / "file.safetensors")
    export.save_model(src.eval(), path)
    args = _recipe_args(["--init-weights", path, "--scale-ori", "--lr", "1e-4",
                         "--lr-geo", "1e-2"])
    model = T.build_model(args, T.make_config("paper", args.scale_ori)).eval()
    assert model.cfg.encoder_scale_ori
    g = torch.Generator().manual_seed(1)
    n = 30
    data = {"kpts0": torch.rand(1, n, 2, generator=g) * 400,
            "kpts1": torch.rand(1, n, 2, generator=g) * 400,
            "size0": torch.tensor([[640.0, 480.0]]), "size1": torch.tensor([[640.0, 480.0]]),
            "desc0": torch.rand(1, n, 128, generator=g), "desc1": torch.rand(1, n, 128, generator=g),
            "kscale0": 2 + 20 * torch.rand(1, n, generator=g),
            "kscale1": 2 + 20 * torch.rand(1, n, generator=g),
            "kori0": 2 * math.pi * torch.rand(1, n, generator=g),
            "kori1": 2 * math.pi * torch.rand(1, n, generator=g)}
    ref = export.load_model(path).eval()(data)["log_p"]
    with torch.no_grad():
        assert torch.allclose(model(data)["log_p"], ref, atol=1e-5)
    # the three new columns are their own tensor, in their own optimizer group at --lr-geo
    opt = T.build_optimizer(model, args)
    geo = [g for g in opt.param_groups if g["name"] == "kenc_geo"]
    assert len(geo) == 1 and [tuple(p.shape) for p in geo[0]["params"]] == [(32, 3)]
    assert math.isclose(geo[0]["lr_mult"], 100.0)
    # an export folds them back into the plain first weight, and says the encoder reads them
    with torch.no_grad():
        model.kenc.lins[0].parametrizations.weight.original1.fill_(0.25)
    plain = T.plain_copy(model)
    w = plain.state_dict()["kenc.lins.0.weight"]
    assert w.shape == (32, 5) and torch.all(w[:, 2:] == 0.25)
    out = str(tmp_path / "out.safetensors")
    export.save_model(plain, out)
    assert export.load_model(out).cfg.encoder_scale_ori
