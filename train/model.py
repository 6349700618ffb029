"""MaKeGNN PyTorch reference model.

Follows docs/model.md (the design page) exactly; the Rust engine (src/engine) reproduces this file.
Every parameter name in ``state_dict()`` is the tensor name in the safetensors weights file
(see docs/weights.md), so export is 1:1.

Tensors are point-major: features have shape (B, n, D). All images of one batch have the same
number of keypoints (training pads to a fixed count); inference uses B = 1 and any n >= 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn

BN_EPS = 1e-5
CN_EPS = 1e-3
NMS_SIGMA = 0.05
DEFAULT_RATIO = 128.0 / 2000.0
# Match threshold of a file without `match_threshold` metadata (the Rust engine's default too).
DEFAULT_THRESHOLD = 0.2


@dataclass
class Config:
    descriptor_dim: int = 128
    heads: int = 4
    ica_layers: int = 3
    bcas_layers: int = 6
    encoder_channels: list[int] = field(default_factory=lambda: [32, 64, 128, 256])
    encoder_scores: bool = False
    # the keypoint encoder also reads each keypoint's SIFT size and orientation
    # (``keypoint_geometry``), as LightGlue's SIFT configuration does; not in the paper, and the
    # Rust engine does not read it yet (a file with it fails the engine's shape checks)
    encoder_scale_ori: bool = False

    def to_metadata(self) -> dict[str, str]:
        meta = {
            "descriptor_dim": str(self.descriptor_dim),
            "heads": str(self.heads),
            "ica_layers": str(self.ica_layers),
            "bcas_layers": str(self.bcas_layers),
            "encoder_channels": ",".join(str(c) for c in self.encoder_channels),
            "encoder_scores": "true" if self.encoder_scores else "false",
        }
        if self.encoder_scale_ori:  # absent means false: existing files stay as they are
            meta["encoder_scale_ori"] = "true"
        return meta

    @staticmethod
    def from_metadata(meta: dict[str, str]) -> "Config":
        return Config(
            descriptor_dim=int(meta["descriptor_dim"]),
            heads=int(meta["heads"]),
            ica_layers=int(meta["ica_layers"]),
            bcas_layers=int(meta["bcas_layers"]),
            encoder_channels=[int(c) for c in meta["encoder_channels"].split(",") if c],
            encoder_scores=meta["encoder_scores"] == "true",
            encoder_scale_ori=meta.get("encoder_scale_ori", "false") == "true",
        )

    @staticmethod
    def paper() -> "Config":
        return Config()

    @staticmethod
    def superglue() -> "Config":
        # SuperGlue architecture: 9 full (self + cross) layers, (x, y, score) encoder.
        return Config(ica_layers=9, bcas_layers=0, encoder_scores=True)


class BatchNorm(nn.BatchNorm1d):
    """BatchNorm over the channel axis of point-major (B, n, C) tensors."""

    def __init__(self, c: int):
        super().__init__(c, eps=BN_EPS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, n, C)
        return super().forward(x.transpose(1, 2)).transpose(1, 2)


class MLP(nn.Module):
    """Linear layers; BatchNorm + ReLU after every layer except the last."""

    def __init__(self, channels: list[int]):
        super().__init__()
        self.lins = nn.ModuleList(nn.Linear(a, b) for a, b in zip(channels[:-1], channels[1:]))
        self.bns = nn.ModuleList(BatchNorm(c) for c in channels[1:-1])
        nn.init.zeros_(self.lins[-1].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, lin in enumerate(self.lins):
            x = lin(x)
            if i < len(self.bns):
                x = torch.relu(self.bns[i](x))
        return x


class Attention(nn.Module):
    """A(X, Y, w) = Merge(softmax(Q K^T / sqrt(d)) (w * V)), heads as contiguous channel blocks."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        # Diagnostics (train/diagnostics.py): a list here collects, per call, the mean over
        # queries and heads of the attention entropy divided by log(keys) (1 = uniform).
        self.record: list | None = None
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.merge = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, y: torch.Tensor, w: torch.Tensor | None,
                bias: torch.Tensor | None = None) -> torch.Tensor:
        """``bias`` (B, H, n, m), optional: added to the logits before the softmax (the network
        has none; probe_position_code.py's relative position term uses it)."""
        b, n, dim = x.shape
        m = y.shape[1]
        h = self.heads
        d = dim // h
        q = self.q(x).view(b, n, h, d).transpose(1, 2)  # (B, H, n, d)
        k = self.k(y).view(b, m, h, d).transpose(1, 2)
        v = self.v(y)
        if w is not None:
            v = v * w.unsqueeze(-1)
        v = v.view(b, m, h, d).transpose(1, 2)
        logits = torch.einsum("bhnd,bhmd->bhnm", q, k) / math.sqrt(d)
        if bias is not None:
            logits = logits + bias
        prob = torch.softmax(logits, dim=-1)
        if self.record is not None and m > 1:
            with torch.no_grad():
                pf = prob.float()
                ent = -(pf * torch.log(pf.clamp_min(1e-30))).sum(-1)
                self.record.append(float(ent.mean() / math.log(m)))
        out = torch.einsum("bhnm,bhmd->bhnd", prob, v)
        return self.merge(out.transpose(1, 2).reshape(b, n, dim))


class Propagation(nn.Module):
    """G(X, Y, w) = X + MLP(2D, 2D, D)([X || A(X, Y, w)])."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.attn = Attention(dim, heads)
        self.mlp = MLP([2 * dim, 2 * dim, dim])

    def forward(self, x, y, w=None):
        return x + self.mlp(torch.cat([x, self.attn(x, y, w)], dim=-1))


class ICALayer(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.self_attn = Propagation(dim, heads)
        self.cross_attn = Propagation(dim, heads)

    def forward(self, f0, f1):
        s0 = self.self_attn(f0, f0)
        s1 = self.self_attn(f1, f1)
        return self.cross_attn(s0, s1), self.cross_attn(s1, s0)


def instance_norm(x: torch.Tensor) -> torch.Tensor:
    """Per (image, channel) normalisation over points, biased variance, no affine."""
    mean = x.mean(dim=1, keepdim=True)
    xc = x - mean
    var = (xc * xc).mean(dim=1, keepdim=True)
    return xc / torch.sqrt(var + CN_EPS)


class CNUnit(nn.Module):
    """InstanceNorm -> BatchNorm -> ReLU -> Linear."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.bn = BatchNorm(c_in)
        self.lin = nn.Linear(c_in, c_out)

    def forward(self, x):
        return self.lin(torch.relu(self.bn(instance_norm(x))))


class Predictor(nn.Module):
    """Matchability predictor: four CN units 3D->3D->D->D->1 plus a 3D->1 linear shortcut."""

    def __init__(self, dim: int):
        super().__init__()
        chans = [3 * dim, 3 * dim, dim, dim, 1]
        self.cn = nn.ModuleList(CNUnit(a, b) for a, b in zip(chans[:-1], chans[1:]))
        self.shortcut = nn.Linear(3 * dim, 1)

    def forward(self, x):  # (B, n, 3D) -> (B, n)
        y = x
        for unit in self.cn:
            y = unit(y)
        # float: under bf16 autocast (training) a bf16 sigmoid would cap -log(1 - g) near 5.5
        return torch.sigmoid((y + self.shortcut(x)).float()).squeeze(-1)


def normalize_keypoints(kpts: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """p' = (p - (W/2, H/2)) / (0.7 * max(W, H)); kpts (B, n, 2), size (B, 2) = (W, H)."""
    size = size.to(kpts.dtype)
    center = size / 2
    scale = 0.7 * size.max(dim=1).values
    return (kpts - center[:, None, :]) / scale[:, None, None]


# the per-keypoint inputs of ``Config.encoder_scale_ori``: SIFT size (diameter, px) and
# orientation (radians) of each image's keypoints
GEOMETRY_KEYS = ["kscale0", "kscale1", "kori0", "kori1"]
# log2 of a SIFT size in units of the position normalisation (0.7 max(W, H)), plus this offset,
# is about 0 for a size of 8 px in a 640-px-wide image
SCALE_LOG_OFFSET = 6.0


def keypoint_geometry(ksize: torch.Tensor, kori: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """(B, n, 3) encoder inputs of ``Config.encoder_scale_ori``: log2 of the SIFT size over
    0.7 max(W, H) (the position normalisation, so the input does not change when an image and
    its keypoints are resized together) plus SCALE_LOG_OFFSET, cos and sin of the orientation.
    ksize, kori (B, n); size (B, 2) = (W, H)."""
    unit = 0.7 * size.to(ksize.dtype).max(dim=1).values[:, None]
    ls = torch.log2(ksize.clamp_min(1e-3) / unit) + SCALE_LOG_OFFSET
    return torch.stack([ls, kori.cos(), kori.sin()], dim=-1)


def nms_radius(p: torch.Tensor) -> float:
    """0.05 * mean pairwise distance over i != j (float64, row-chunked); 0 when n < 2."""
    n = p.shape[0]
    if n < 2:
        return 0.0
    p64 = p.to(torch.float64)
    total = 0.0
    for s in range(0, n, 2048):
        total += torch.cdist(p64[s : s + 2048], p64).sum().item()
    return NMS_SIGMA * total / (n * (n - 1))


def num_samples(n: int, ratio: float | None, k: int | None) -> int:
    if n == 0:
        return 0
    if k is None:
        k = int(math.floor(ratio * n + 0.5))
    return max(1, min(k, n))


def nms_neighbours(p: torch.Tensor, radius: float) -> torch.Tensor | None:
    """(n, n) bool: |p_i - p_j|^2 < radius^2 in float64, or None when radius is 0. Positions do
    not change across BCAS layers, so a forward computes this once per image (small n only:
    ``sample_matchable`` recomputes it in row chunks when given None with radius > 0)."""
    if radius <= 0:
        return None
    p64 = p.detach().to(torch.float64)
    dx = p64[:, None, 0] - p64[None, :, 0]
    dy = p64[:, None, 1] - p64[None, :, 1]
    return (dx * dx + dy * dy) < radius * radius


NMS_PRECOMPUTE_MAX = 4096  # images up to this many points keep their (n, n) neighbour mask


def sample_matchable(p: torch.Tensor, gamma: torch.Tensor, radius: float, k: int,
                     neighbours: torch.Tensor | None = None) -> torch.Tensor:
    """Radius NMS + top-k with deterministic ties; always returns exactly k indices.

    p (n, 2) normalised coordinates, gamma (n,). A point survives iff no point ranked before it
    (higher gamma, ties to the lower index) lies strictly within ``radius`` (squared distances
    compared in float64). Survivors in rank order, then suppressed points in rank order.
    ``neighbours``: ``nms_neighbours(p, radius)`` if already computed (same result).
    """
    n = p.shape[0]
    g = gamma.detach().to(torch.float64)
    idx = torch.arange(n, device=p.device)
    p64 = p.detach().to(torch.float64)
    r2 = radius * radius
    survive = torch.ones(n, dtype=torch.bool, device=p.device)
    if r2 > 0:
        for s in range(0, n, 1024):
            if neighbours is not None:
                near = neighbours[s : s + 1024]
            else:
                ps = p64[s : s + 1024]
                dx = ps[:, None, 0] - p64[None, :, 0]
                dy = ps[:, None, 1] - p64[None, :, 1]
                near = (dx * dx + dy * dy) < r2
            gs = g[s : s + 1024, None]
            before = (g[None, :] > gs) | ((g[None, :] == gs) & (idx[None, :] < idx[s : s + 1024, None]))
            survive[s : s + 1024] = ~(near & before).any(dim=1)
    # Rank: gamma descending, index ascending (stable sort on -gamma keeps index order).
    order = torch.sort(-g, stable=True).indices
    ranked = torch.cat([order[survive[order]], order[~survive[order]]])
    return ranked[:k]


class BCASLayer(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.pred = Predictor(dim)

    def forward(self, f0, f1, g0_prev, g1_prev):
        fg0 = (torch.softmax(g0_prev, dim=1).unsqueeze(-1) * f0).sum(1)  # (B, D)
        fg1 = (torch.softmax(g1_prev, dim=1).unsqueeze(-1) * f1).sum(1)
        n0, n1 = f0.shape[1], f1.shape[1]
        x0 = torch.cat([f0, fg0[:, None].expand(-1, n0, -1), fg1[:, None].expand(-1, n0, -1)], -1)
        x1 = torch.cat([f1, fg1[:, None].expand(-1, n1, -1), fg0[:, None].expand(-1, n1, -1)], -1)
        return self.pred(x0), self.pred(x1)


class MKACALayer(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.infuse = Propagation(dim, heads)
        self.refine = Propagation(dim, heads)
        self.intra = Propagation(dim, heads)
        self.inter = Propagation(dim, heads)

    def forward(self, f0, f1, g0, g1, m0, m1):
        # m0, m1: (B, k) sampled indices.
        dim = f0.shape[-1]
        fm0 = torch.gather(f0, 1, m0[..., None].expand(-1, -1, dim))
        fm1 = torch.gather(f1, 1, m1[..., None].expand(-1, -1, dim))
        gm0 = torch.gather(g0, 1, m0)
        gm1 = torch.gather(g1, 1, m1)
        fm0 = self.refine_pair(self.infuse(fm0, f0, g0))
        fm1 = self.refine_pair(self.infuse(fm1, f1, g1))
        h0 = self.intra(f0, fm0, gm0)
        h1 = self.intra(f1, fm1, gm1)
        return self.inter(h0, fm1, gm1), self.inter(h1, fm0, gm0)

    def refine_pair(self, fm):
        return self.refine(fm, fm)


# Differentiate only the last this many Sinkhorn iterations when training (0: all of them).
# train.py --sinkhorn-grad-iters sets it; inference never has z.requires_grad.
SINKHORN_GRAD_ITERS = 0
# How the undifferentiated first iterations run (train.py --sinkhorn-free): "scaling", the same
# iteration in the multiplicative form in f64 (two matrix-vector products an iteration instead of
# two log-sum-exps; about 3x faster), or "log", the log domain in f32 as inference runs it.
SINKHORN_FREE = "scaling"


def sinkhorn_scaling(z: torch.Tensor, log_mu: torch.Tensor, log_nu: torch.Tensor,
                     iters: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``iters`` iterations of log_sinkhorn's (u, v) update from v = 0, in the scaling form:
    P = diag(a) K diag(b) with K = exp(z - row max), in f64 so that neither K nor the scalings
    under- or overflow. Returns (u, v) in the log domain, in z's dtype."""
    with torch.autocast(z.device.type, enabled=False):  # bmm would run in bf16 under autocast
        return _sinkhorn_scaling(z, log_mu, log_nu, iters)


def _sinkhorn_scaling(z, log_mu, log_nu, iters):
    zd = z.double()
    r = zd.amax(dim=2)
    k = torch.exp(zd - r[:, :, None])
    kt = k.transpose(1, 2).contiguous()
    mu, nu = log_mu.double().exp(), log_nu.double().exp()
    b = torch.ones_like(nu)
    a = torch.ones_like(mu)
    for _ in range(iters):
        a = mu / torch.bmm(k, b[:, :, None])[..., 0]
        b = nu / torch.bmm(kt, a[:, :, None])[..., 0]
    return (a.log() - r).to(z.dtype), b.log().to(z.dtype)


def log_sinkhorn(z: torch.Tensor, iters: int) -> torch.Tensor:
    """Log-domain Sinkhorn with SuperGlue marginals on the (M+1) x (N+1) matrix z (B, M+1, N+1)."""
    b, m1, n1 = z.shape
    m, n = m1 - 1, n1 - 1
    one = z.new_tensor(1.0)
    ms, ns = (m * one), (n * one)
    norm = -(ms + ns).log()
    log_mu = torch.cat([norm.expand(m), ns.log()[None] + norm]).expand(b, -1)
    log_nu = torch.cat([norm.expand(n), ms.log()[None] + norm]).expand(b, -1)
    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    # Training only (SINKHORN_GRAD_ITERS): the first iterations run without autograd, the last
    # ones are differentiated. With SINKHORN_FREE "log" the forward values are the same ops in
    # the same order either way; "scaling" reaches the same iterates to float rounding.
    free = max(0, iters - SINKHORN_GRAD_ITERS) if SINKHORN_GRAD_ITERS and z.requires_grad else 0
    with torch.no_grad():
        zd = z.detach()
        if free and SINKHORN_FREE == "scaling":
            u, v = sinkhorn_scaling(zd, log_mu, log_nu, free)
        else:
            for _ in range(free):
                u = log_mu - torch.logsumexp(zd + v[:, None, :], dim=2)
                v = log_nu - torch.logsumexp(zd + u[:, :, None], dim=1)
    for _ in range(iters - free):
        u = log_mu - torch.logsumexp(z + v[:, None, :], dim=2)
        v = log_nu - torch.logsumexp(z + u[:, :, None], dim=1)
    return z + u[:, :, None] + v[:, None, :] - norm


class MaKeGNN(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        dim = cfg.descriptor_dim
        assert dim % cfg.heads == 0
        in_ch = 2 + int(cfg.encoder_scores) + 3 * int(cfg.encoder_scale_ori)
        self.kenc = MLP([in_ch, *cfg.encoder_channels, dim])
        self.ica = nn.ModuleList(ICALayer(dim, cfg.heads) for _ in range(cfg.ica_layers))
        self.bcas = nn.ModuleList(BCASLayer(dim) for _ in range(cfg.bcas_layers))
        self.mkaca = nn.ModuleList(MKACALayer(dim, cfg.heads) for _ in range(cfg.bcas_layers))
        self.final_proj = nn.Linear(dim, dim)
        self.bin_score = nn.Parameter(torch.tensor([1.0]))

    @torch.no_grad()
    def init_for_matching(self, proj_scale: float = 14.0, qk_gain: float = 1.0,
                          cross_identity: float = 0.0, self_identity: float = 0.0) -> None:
        """Training initialisation (not part of the architecture): every residual branch starts
        at zero (the last linear layer of the encoder and of each G's MLP is zero-initialised,
        weights as well as biases) and the final projection is a scaled identity. The untrained
        network then is the identity on L2-normalised descriptors, so S starts as a scaled
        cosine similarity and Sinkhorn as a soft mutual nearest neighbour; training refines it.
        On a CPU budget of a few thousand steps this head start is what makes training useful.

        ``qk_gain`` multiplies every attention query and key weight matrix (PyTorch's default
        init otherwise). Features start as unit-norm descriptors (about 0.09 per channel), and
        with the default init their attention logits spread across keys by about 0.003: every
        attention is a plain mean and its gradient with respect to q and k is tiny. A gain g
        multiplies the logits by g^2 (train/README.md "Diagnostics").

        ``cross_identity`` = a > 0 starts every cross-image attention (ICA cross, MKACA inter) as
        a soft nearest-neighbour lookup: W_q = W_k = a x the identity (zero biases), so head h's
        logit is a^2 <x_i, y_j>_h / sqrt(d) over its own block of descriptor channels, the same
        scaled-cosine head start the final projection gets.

        ``self_identity`` = b > 0 starts the within-image attentions (ICA self, MKACA infuse,
        refine and intra) the same way, W_q = W_k = b x the identity: each point attends to the
        points of its own image whose descriptors look alike, itself the most. A small b keeps
        that focus mild (b = 8: logits b^2 <x_i, x_j>_h / sqrt(d), about 2.8 for the point
        itself against 1.4 for a descriptor at cosine 0.5); at 0 they keep PyTorch's init, whose
        logits differ by about 1e-3 across keys (a plain mean, with almost no gradient).
        """
        nn.init.zeros_(self.kenc.lins[-1].weight)
        for mod in self.modules():
            if isinstance(mod, Propagation):
                nn.init.zeros_(mod.mlp.lins[-1].weight)
            if isinstance(mod, Attention):
                mod.q.weight.mul_(qk_gain)
                mod.k.weight.mul_(qk_gain)
        if cross_identity > 0:
            eye = cross_identity * torch.eye(self.cfg.descriptor_dim)
            cross = [layer.cross_attn.attn for layer in self.ica]
            cross += [layer.inter.attn for layer in self.mkaca]
            for att in cross:
                for lin in (att.q, att.k):
                    lin.weight.copy_(eye)
                    nn.init.zeros_(lin.bias)
        if self_identity > 0:
            eye = self_identity * torch.eye(self.cfg.descriptor_dim)
            within = [layer.self_attn.attn for layer in self.ica]
            within += [blk.attn for layer in self.mkaca
                       for blk in (layer.infuse, layer.refine, layer.intra)]
            for att in within:
                for lin in (att.q, att.k):
                    lin.weight.copy_(eye)
                    nn.init.zeros_(lin.bias)
        dim = self.cfg.descriptor_dim
        self.final_proj.weight.copy_(proj_scale * torch.eye(dim))
        nn.init.zeros_(self.final_proj.bias)

    def geometry(self, data: dict, i: int) -> torch.Tensor | None:
        """Image i's ``keypoint_geometry`` when the encoder reads it, else None."""
        if not self.cfg.encoder_scale_ori:
            return None
        if f"kscale{i}" not in data or f"kori{i}" not in data:
            raise KeyError(f"this model reads SIFT sizes and orientations: kscale{i} and kori{i}"
                           " are missing from the input")
        return keypoint_geometry(data[f"kscale{i}"], data[f"kori{i}"], data[f"size{i}"])

    def encoder_input(self, kpts_n, scores=None, geom=None):
        """The keypoint encoder's input: [x, y, (score), (log size, cos ori, sin ori)]."""
        x = kpts_n
        if self.cfg.encoder_scores:
            x = torch.cat([kpts_n, scores[..., None]], dim=-1)
        if self.cfg.encoder_scale_ori:
            x = torch.cat([x, geom.to(x.dtype)], dim=-1)
        return x

    def encode(self, kpts_n, desc, scores, geom=None):
        """desc + MLP(``encoder_input``)."""
        desc = torch.nn.functional.normalize(desc, p=2.0, dim=-1, eps=1e-12)
        return desc + self.kenc(self.encoder_input(kpts_n, scores, geom))

    def forward(self, data: dict, ratio: float = DEFAULT_RATIO, k: int | None = None,
                sinkhorn_iters: int = 100, threshold: float = DEFAULT_THRESHOLD,
                keep: bool = False, prune: float = 0.0, exit_confidence: float = 0.0,
                deep: tuple[int, ...] = ()) -> dict:
        """data: kpts0/1 (B, n, 2) pixels, size0/1 (B, 2) = (W, H), desc0/1 (B, n, D),
        optional scores0/1 (B, n). Returns log_P, matches, scores, gammas (per BCAS layer),
        sampled indices; with keep=True also the intermediate features.

        ``prune`` > 0 (inference, B = 1; docs/model.md "Pruning"): after each BCAS layer, a point
        whose gamma is below ``prune`` is pruned for good, except the top k of its image by gamma:
        later MKACA layers leave its feature as it is (it still counts in the BCAS statistics
        and as a key), and it stays out of the optimal matching, unmatched. ``active`` holds
        each layer's masks of the points still active after it; log_P is over the points active
        at the end. Everything else has the unpruned shapes.

        ``exit_confidence`` = a > 0 (inference, B = 1; docs/model.md "Early exit"): after each
        MKACA layer of ``exit_layers``, the plan of that layer's features after
        EXIT_CHECK_ITERATIONS Sinkhorn iterations; when a share >= a of the (active) points of
        both images is confident there (one column or row of the plan, a match or the dustbin,
        holds >= EXIT_POINT_CONFIDENCE of its mass), the full optimal matching of those features
        is the answer and the later layers do not run. ``layers_run`` counts the BCAS+MKACA layers
        run.

        ``deep`` (training): after each MKACA layer listed (0-based), the log assignment of that
        layer's features by the same final projection, dustbin and Sinkhorn, in
        ``log_p_layers`` (deep supervision: what early exit answers with)."""
        if prune > 0 or exit_confidence > 0:
            return self._forward_adaptive(data, ratio, k, sinkhorn_iters, threshold, keep, prune,
                                          exit_confidence)
        kp0, kp1 = data["kpts0"], data["kpts1"]
        b, m, n = kp0.shape[0], kp0.shape[1], kp1.shape[1]
        out: dict = {"feats": [], "gammas": [], "indices": []}
        if m == 0 or n == 0:
            out["matches0"] = kp0.new_full((b, m), -1, dtype=torch.long)
            out["matches1"] = kp1.new_full((b, n), -1, dtype=torch.long)
            out["mscores0"] = kp0.new_zeros((b, m))
            out["mscores1"] = kp1.new_zeros((b, n))
            out["gamma0"] = kp0.new_zeros((b, m))
            out["gamma1"] = kp1.new_zeros((b, n))
            return out
        p0 = normalize_keypoints(kp0, data["size0"])
        p1 = normalize_keypoints(kp1, data["size1"])
        s0 = data.get("scores0")
        s1 = data.get("scores1")
        if s0 is None:
            s0 = kp0.new_ones((b, m))
        if s1 is None:
            s1 = kp1.new_ones((b, n))
        f0 = self.encode(p0, data["desc0"], s0, self.geometry(data, 0))
        f1 = self.encode(p1, data["desc1"], s1, self.geometry(data, 1))
        if keep:
            out["enc0"], out["enc1"] = f0, f1
        for layer in self.ica:
            f0, f1 = layer(f0, f1)
            if keep:
                out["feats"].append((f0, f1))
        if len(self.bcas) > 0:
            r0 = [nms_radius(p0[i]) for i in range(b)]
            r1 = [nms_radius(p1[i]) for i in range(b)]
            k0 = num_samples(m, ratio, k)
            k1 = num_samples(n, ratio, k)
            nb0 = [nms_neighbours(p0[i], r0[i]) if m <= NMS_PRECOMPUTE_MAX else None
                   for i in range(b)]
            nb1 = [nms_neighbours(p1[i], r1[i]) if n <= NMS_PRECOMPUTE_MAX else None
                   for i in range(b)]
        g0 = f0.new_ones((b, m))
        g1 = f1.new_ones((b, n))
        for l, (bcas, mkaca) in enumerate(zip(self.bcas, self.mkaca)):
            g0, g1 = bcas(f0, f1, g0, g1)
            with torch.no_grad():
                i0 = torch.stack([sample_matchable(p0[i], g0[i], r0[i], k0, nb0[i])
                                  for i in range(b)])
                i1 = torch.stack([sample_matchable(p1[i], g1[i], r1[i], k1, nb1[i])
                                  for i in range(b)])
            out["gammas"].append((g0, g1))
            out["indices"].append((i0, i1))
            f0, f1 = mkaca(f0, f1, g0, g1, i0, i1)
            if keep:
                out["feats"].append((f0, f1))
            if l in deep and l < len(self.bcas) - 1:
                out.setdefault("log_p_layers", []).append(optimal_matching(
                    self.final_proj(f0), self.final_proj(f1), self.bin_score, sinkhorn_iters))
        log_p = optimal_matching(self.final_proj(f0), self.final_proj(f1), self.bin_score,
                                 sinkhorn_iters)
        out["log_p"] = log_p
        out.update(extract_matches(log_p, threshold))
        if out["gammas"]:
            out["gamma0"], out["gamma1"] = out["gammas"][-1]
        else:
            # SuperGlue config has no BCAS layer: matchability is the probability of not being
            # assigned to the dustbin.
            out["gamma0"] = 1 - log_p[:, :-1, -1].exp()
            out["gamma1"] = 1 - log_p[:, -1, :-1].exp()
        return out


    def _forward_adaptive(self, data, ratio, k, sinkhorn_iters, threshold, keep, prune,
                          exit_confidence) -> dict:
        kp0, kp1 = data["kpts0"], data["kpts1"]
        assert kp0.shape[0] == 1, "pruning and early exit run one pair at a time"
        if len(self.bcas) == 0 or kp0.shape[1] == 0 or kp1.shape[1] == 0:
            out = self.forward(data, ratio, k, sinkhorn_iters, threshold, keep)
            out["layers_run"] = len(self.bcas)
            return out
        ns = [kp0.shape[1], kp1.shape[1]]
        p = [normalize_keypoints(kp0, data["size0"]), normalize_keypoints(kp1, data["size1"])]
        s = [data.get("scores0"), data.get("scores1")]
        s = [x if x is not None else kp.new_ones((1, c)) for x, kp, c in zip(s, (kp0, kp1), ns)]
        f = [self.encode(p[0], data["desc0"], s[0], self.geometry(data, 0)),
             self.encode(p[1], data["desc1"], s[1], self.geometry(data, 1))]
        out: dict = {"feats": [], "gammas": [], "indices": [], "active": []}
        if keep:
            out["enc0"], out["enc1"] = f[0], f[1]
        for layer in self.ica:
            f = list(layer(f[0], f[1]))
            if keep:
                out["feats"].append(tuple(f))
        radius = [nms_radius(p[i][0]) for i in range(2)]
        ks = [num_samples(ns[i], ratio, k) for i in range(2)]
        alive = [torch.ones(c, dtype=torch.bool) for c in ns]
        g = [f[0].new_ones((1, ns[0])), f[1].new_ones((1, ns[1]))]
        checks = exit_layers(len(self.bcas)) if exit_confidence > 0 else []
        log_p = None
        out["layers_run"] = 0
        for l, (bcas, mkaca) in enumerate(zip(self.bcas, self.mkaca)):
            out["layers_run"] = l + 1
            g = list(bcas(f[0], f[1], g[0], g[1]))
            out["gammas"].append(tuple(g))
            for i in range(2):
                alive[i] &= prune_keep(g[i][0], prune, ks[i])
            out["active"].append(tuple(a.clone() for a in alive))
            with torch.no_grad():
                idx = [sample_matchable(p[i][0], g[i][0], radius[i], ks[i])[None] for i in range(2)]
            out["indices"].append(tuple(idx))
            # The reference updates every point and keeps the pruned ones' old features; the
            # engine computes the intra/inter updates of the active points only.
            new = mkaca(f[0], f[1], g[0], g[1], idx[0], idx[1])
            f = [torch.where(alive[i][None, :, None], new[i], f[i]) for i in range(2)]
            if keep:
                out["feats"].append(tuple(f))
            if l in checks:
                # The check decides on the first EXIT_CHECK_ITERATIONS Sinkhorn iterations; on
                # exit the answer is the full matching of these features (the engine continues
                # the same Sinkhorn, which gives the same plan).
                act = [torch.nonzero(a).squeeze(1) for a in alive]
                md = [self.final_proj(f[i][:, act[i]]) for i in range(2)]
                lp = optimal_matching(md[0], md[1], self.bin_score,
                                      min(EXIT_CHECK_ITERATIONS, sinkhorn_iters))
                share = confident_share(lp)
                out.setdefault("exit_checks", []).append((l, share, lp))
                if share >= exit_confidence:
                    log_p = optimal_matching(md[0], md[1], self.bin_score, sinkhorn_iters)
                    break
        act = [torch.nonzero(a).squeeze(1) for a in alive]
        if log_p is None:
            log_p = optimal_matching(self.final_proj(f[0][:, act[0]]),
                                     self.final_proj(f[1][:, act[1]]), self.bin_score,
                                     sinkhorn_iters)
        out["log_p"] = log_p
        local = extract_matches(log_p, threshold)
        for i, (a, o) in enumerate([(act[0], act[1]), (act[1], act[0])]):
            mt = kp0.new_full((1, ns[i]), -1, dtype=torch.long)
            ms = kp0.new_zeros((1, ns[i]))
            lm = local[f"matches{i}"][0]
            mt[0, a] = torch.where(lm >= 0, o[lm.clamp_min(0)], lm)
            ms[0, a] = local[f"mscores{i}"][0].to(ms.dtype)
            out[f"matches{i}"], out[f"mscores{i}"] = mt, ms
        out["gamma0"], out["gamma1"] = g
        return out


# Early exit: a point is confident when one entry of its row (image A) or column (image B) of
# the plan, a real match or the dustbin, holds at least this much of its mass (which is 1).
EXIT_POINT_CONFIDENCE = 0.9
# Early exit: a check decides on the plan after this many Sinkhorn iterations (or fewer, if the
# matching runs fewer).
EXIT_CHECK_ITERATIONS = 20


def exit_layers(layers: int) -> list[int]:
    """The MKACA layers (0-based) after which early exit is checked: from the middle one up to
    the last but one (2, 3, 4 of 6; 0 of 2)."""
    return list(range((layers + 1) // 2 - 1, layers - 1))


def confident_share(log_p: torch.Tensor) -> float:
    """The share of real rows and columns of a plan (1, M+1, N+1) with an entry >=
    EXIT_POINT_CONFIDENCE (a match above 0.5 is mutual, so this counts mutual matches with a
    score >= 0.9 and points whose dustbin entry is >= 0.9)."""
    p = log_p[0].exp()
    rows = (p[:-1, :] >= EXIT_POINT_CONFIDENCE).any(1)
    cols = (p[:, :-1] >= EXIT_POINT_CONFIDENCE).any(0)
    return float(rows.sum() + cols.sum()) / max(1, rows.numel() + cols.numel())


def prune_keep(gamma: torch.Tensor, prune: float, k: int) -> torch.Tensor:
    """Which points one BCAS layer keeps at pruning threshold ``prune`` (bool, one per point):
    gamma >= prune, or among the top k by gamma (descending, ties to the lower index)."""
    order = torch.sort(-gamma.detach().to(torch.float64), stable=True).indices
    top = torch.zeros(gamma.shape[0], dtype=torch.bool)
    top[order[:k]] = True
    return (gamma >= prune) | top


def optimal_matching(md0: torch.Tensor, md1: torch.Tensor, bin_score: torch.Tensor,
                     iters: int) -> torch.Tensor:
    """Log assignment (B, M+1, N+1) of the final projections (B, M, D), (B, N, D): scores
    <md0, md1> / sqrt(D), augmented with the dustbin score (shape (1,)) as last row and column,
    then log-domain Sinkhorn."""
    b, m, n = md0.shape[0], md0.shape[1], md1.shape[1]
    s = torch.einsum("bmd,bnd->bmn", md0, md1) / math.sqrt(md0.shape[-1])
    z = torch.cat([
        torch.cat([s, bin_score.expand(b, m, 1)], dim=2),
        bin_score.expand(b, 1, n + 1),
    ], dim=1)
    return log_sinkhorn(z.float(), iters)  # float: under bf16 autocast the einsum is bf16


def extract_matches(log_p: torch.Tensor, threshold: float) -> dict:
    inner = log_p[:, :-1, :-1]
    max0, idx0 = inner.max(2)
    max1, idx1 = inner.max(1)
    ar0 = torch.arange(idx0.shape[1], device=log_p.device)[None]
    ar1 = torch.arange(idx1.shape[1], device=log_p.device)[None]
    mutual0 = ar0 == idx1.gather(1, idx0)
    mutual1 = ar1 == idx0.gather(1, idx1)
    zero = inner.new_tensor(0.0)
    ms0 = torch.where(mutual0, max0.exp(), zero)
    ms1 = torch.where(mutual1, ms0.gather(1, idx1), zero)
    valid0 = mutual0 & (ms0 > threshold)
    valid1 = mutual1 & valid0.gather(1, idx1)
    return {
        "matches0": torch.where(valid0, idx0, idx0.new_tensor(-1)),
        "matches1": torch.where(valid1, idx1, idx1.new_tensor(-1)),
        "mscores0": torch.where(valid0, ms0, zero),
        "mscores1": torch.where(valid1, ms1, zero),
    }
