"""model.py's optional SIFT size and orientation inputs (``Config.encoder_scale_ori``)."""
import math

import pytest
import torch

import model as M


def test_keypoint_geometry_follows_the_position_normalisation():
    size = torch.tensor([[640.0, 480.0]])
    ksize = torch.tensor([[8.0, 16.0, 2.0]])
    kori = torch.tensor([[0.0, math.pi / 2, math.pi]])
    g = M.keypoint_geometry(ksize, kori, size)
    assert g.shape == (1, 3, 3)
    # one octave of size is one unit; 8 px at 640 wide is log2(8 / 448) + 6, about 0.19
    assert torch.allclose(g[0, 1, 0] - g[0, 0, 0], torch.tensor(1.0))
    assert math.isclose(float(g[0, 0, 0]), math.log2(8 / 448) + 6, rel_tol=1e-6)
    assert torch.allclose(g[0, :, 1], torch.tensor([1.0, 0.0, -1.0]), atol=1e-6)
    assert torch.allclose(g[0, :, 2], torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)
    # an image and its keypoints downscaled together give the same input
    assert torch.allclose(M.keypoint_geometry(ksize / 2, kori, size / 2), g)


def test_config_metadata_keeps_old_files_and_round_trips():
    assert "encoder_scale_ori" not in M.Config().to_metadata()
    assert not M.Config.from_metadata(M.Config().to_metadata()).encoder_scale_ori
    cfg = M.Config(encoder_scale_ori=True)
    assert M.Config.from_metadata(cfg.to_metadata()) == cfg


@torch.no_grad()
def test_a_scale_ori_model_needs_sizes_and_orientations():
    torch.manual_seed(0)
    m = M.MaKeGNN(M.Config(encoder_scale_ori=True)).eval()
    n = 20
    data = {"kpts0": torch.rand(1, n, 2) * 400, "kpts1": torch.rand(1, n, 2) * 400,
            "size0": torch.tensor([[640.0, 480.0]]), "size1": torch.tensor([[640.0, 480.0]]),
            "desc0": torch.randn(1, n, 128), "desc1": torch.randn(1, n, 128)}
    with pytest.raises(KeyError, match="kscale0"):
        m(data)
    data |= {"kscale0": torch.full((1, n), 8.0), "kscale1": torch.full((1, n), 8.0),
             "kori0": torch.zeros(1, n), "kori1": torch.zeros(1, n)}
    out = m(data)
    assert out["log_p"].shape == (1, n + 1, n + 1)
    turned = m(data | {"kori1": torch.full((1, n), 1.0)})
    assert not torch.equal(turned["log_p"], out["log_p"])
