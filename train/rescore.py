"""Geometric-consistency rescoring of a model's matches: the reference of the Rust engine's
rescoring stage (src/engine/rescore.rs), whose parameters travel in a weights file's `rescorer`
metadata entry (``Rescorer.dumps``).

Under a homography, or any view change that is locally a similarity, the SIFT orientation of a
true correspondence turns by the local rotation and its size grows by the local scale. A pair's
own confident matches estimate both: the consensus rotation is the circular median of their
orientation differences, the consensus scale the median of their log2 size ratios. A match is
then described by five features (``consistency_features``):

    logit of the model's score, log2 size0, log2 size1,
    |wrap(d_ori - consensus rotation)|, |log2 size ratio - consensus scale|

and rescored by a logistic regression of correctness on them (``Rescorer``), fitted on
validation pairs of the unseen photos (`geometry_consistency.py --write-rescorer`), never on
the evaluation sets. The rescored probability replaces the score: matches are the model's
mutual matches above FLOOR whose rescored probability exceeds the threshold.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import numpy as np

FLOOR = 0.2  # the candidates: the model's mutual matches above this score
CONSENSUS = 0.5  # the matches whose medians set a pair's rotation and scale
FEATURES = ["logit", "log2_size0", "log2_size1", "orientation_error", "scale_error"]


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles in (-2 pi, 2 pi] to (-pi, pi] (one turn added or taken away, as the engine does)."""
    a = np.asarray(a, np.float64)
    return np.where(a > np.pi, a - 2 * np.pi, np.where(a <= -np.pi, a + 2 * np.pi, a))


def circular_median(a: np.ndarray) -> float:
    """The angle of ``a`` (each in (-pi, pi]) minimising the sum of wrapped absolute differences
    to all of them (the first such one in order); 0 for an empty set. Each sum runs in index
    order (a cumulative sum, not numpy's pairwise one), so the engine breaks ties alike."""
    if len(a) == 0:
        return 0.0
    cost = np.cumsum(np.abs(wrap(a[:, None] - a[None, :])), axis=1)[:, -1]
    return float(a[int(np.argmin(cost))])


def consistency_features(score: np.ndarray, size0: np.ndarray, size1: np.ndarray,
                         ori0: np.ndarray, ori1: np.ndarray,
                         consensus: float = CONSENSUS) -> np.ndarray:
    """(m, 5) ``FEATURES`` of a pair's m matches: their scores, and the SIFT sizes (px) and
    orientations (radians; taken modulo 2 pi first) of their two keypoints. All in float64."""
    score = np.asarray(score, np.float64)
    size0, size1 = np.asarray(size0, np.float64), np.asarray(size1, np.float64)
    turn = 2 * np.pi
    d_ori = wrap(np.mod(np.asarray(ori1, np.float64), turn)
                 - np.mod(np.asarray(ori0, np.float64), turn))
    d_scale = np.log2(size1 / size0)
    strong = score > consensus
    c_ori = circular_median(d_ori[strong])
    c_scale = float(np.median(d_scale[strong])) if strong.any() else 0.0
    s = np.clip(score, 1e-6, 1 - 1e-6)
    return np.stack([np.log(s / (1 - s)), np.log2(size0), np.log2(size1),
                     np.abs(wrap(d_ori - c_ori)), np.abs(d_scale - c_scale)], 1)


@dataclass
class Rescorer:
    """p = sigmoid(w . (x - mu) / sd + b) over the columns ``cols`` of ``FEATURES``; a match is
    kept where p > ``threshold`` (calibrated on validation pairs)."""
    cols: list[int]
    mu: list[float]
    sd: list[float]
    w: list[float]
    b: float
    threshold: float = 0.5
    consensus: float = CONSENSUS  # the features' consensus level, as fitted
    floor: float = FLOOR  # the candidates' score floor, as fitted

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return 1 / (1 + np.exp(-self.logit(x)))

    def logit(self, x: np.ndarray) -> np.ndarray:
        """The logistic's argument, summed column by column in order (as the engine does)."""
        z = np.zeros(len(x), np.float64)
        for c, mu, sd, w in zip(self.cols, self.mu, self.sd, self.w):
            z = z + (x[:, c] - mu) / sd * w
        return z + self.b

    def dumps(self) -> str:
        return json.dumps(asdict(self) | {"features": [FEATURES[c] for c in self.cols]})

    @staticmethod
    def loads(text: str) -> "Rescorer":
        d = json.loads(text)
        cols = d.get("cols")
        if not (isinstance(cols, list) and cols and all(
                isinstance(c, int) and 0 <= c < len(FEATURES) for c in cols)):
            raise ValueError(f"cols {cols!r}: a list of columns in 0..{len(FEATURES) - 1}")
        names, want = d.pop("features", None), [FEATURES[c] for c in cols]
        if names is not None and list(names) != want:
            raise ValueError(f"features {names} do not name columns {cols} as {want}")
        return Rescorer(**d)


def fit(x: np.ndarray, correct: np.ndarray, cols: list[int]) -> Rescorer:
    """A logistic regression of ``correct`` on the standardised columns ``cols`` of ``x``."""
    import torch

    xt = torch.tensor(x[:, cols], dtype=torch.float64)
    y = torch.tensor(np.asarray(correct, np.float64))
    mu, sd = xt.mean(0), xt.std(0).clamp_min(1e-9)
    w = torch.zeros(len(cols) + 1, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w], max_iter=300)

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(
            ((xt - mu) / sd) @ w[:-1] + w[-1], y)
        loss.backward()
        return loss
    opt.step(closure)
    w = w.detach()
    return Rescorer(list(cols), mu.tolist(), sd.tolist(), w[:-1].tolist(), float(w[-1]))


def rescore_pair(rescorer: Rescorer, m0: np.ndarray, s0: np.ndarray, f0: dict,
                 f1: dict) -> np.ndarray:
    """The rescored probability of each of image 0's matches (``m0`` >= 0 with score ``s0``
    above the rescorer's floor), 0 elsewhere; ``f0``/``f1`` carry ``kscale`` and ``kori``."""
    out = np.zeros(len(m0), np.float32)
    i = np.nonzero((m0 >= 0) & (s0 > rescorer.floor))[0]
    if len(i) == 0:
        return out
    j = m0[i]
    x = consistency_features(s0[i], f0["kscale"][i], f1["kscale"][j], f0["kori"][i],
                             f1["kori"][j], rescorer.consensus)
    out[i] = rescorer(x)
    return out


def attach(weights: str, rescorer_json: str, out: str, version: str | None = None) -> None:
    """Write ``weights`` with the rescorer of ``rescorer_json`` in its ``rescorer`` metadata (and
    ``model_version`` set to ``version``, if given); the tensors are copied unchanged."""
    from export import copy_with_metadata

    with open(rescorer_json) as fh:
        r = Rescorer.loads(fh.read())
    copy_with_metadata(weights, out, {"rescorer": r.dumps()}
                       | ({"model_version": version} if version else {}))


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description="attach a fitted rescorer (JSON, "
                                 "geometry_consistency.py --write-rescorer) to a weights file")
    ap.add_argument("weights")
    ap.add_argument("rescorer")
    ap.add_argument("out")
    ap.add_argument("--version", default=None, help="the output's model_version")
    args = ap.parse_args()
    attach(args.weights, args.rescorer, args.out, args.version)


if __name__ == "__main__":
    main()
