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
