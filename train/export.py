"""Export a MaKeGNN state dict to the safetensors layout the Rust engine reads (docs/weights.md).

    python train/export.py CHECKPOINT.pt weights/makegnn_rootsift.safetensors [--f16] [--name NAME]
"""

from __future__ import annotations

import argparse
import hashlib
import json

import torch
from safetensors.torch import load_file, save_file

from model import DEFAULT_THRESHOLD, Config, MaKeGNN

FORMAT = "makegnn"
FORMAT_VERSION = "1"


def tensor_checksum(tensors: dict[str, torch.Tensor]) -> str:
    """sha256 over (name, dtype, shape, little-endian bytes) of every tensor, names sorted."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].contiguous()
        h.update(name.encode())
        h.update(str(t.dtype).replace("torch.", "").encode())
        h.update(json.dumps(list(t.shape)).encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def export_tensors(model: MaKeGNN, f16: bool = False) -> dict[str, torch.Tensor]:
    out = {}
    for name, t in model.state_dict().items():
        if name.endswith("num_batches_tracked"):
            continue
        t = t.detach().cpu().to(torch.float16 if f16 else torch.float32).contiguous()
        out[name] = t
    return out


def save_model(model: MaKeGNN, path: str, f16: bool = False, name: str = "makegnn",
               version: str = "0", extra: dict[str, str] | None = None) -> None:
    tensors = export_tensors(model, f16)
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "model_name": name,
            "model_version": version, **model.cfg.to_metadata(), **(extra or {})}
    meta["tensors_sha256"] = tensor_checksum(tensors)
    save_file(tensors, path, metadata=meta)


def file_metadata(path: str) -> dict[str, str]:
    """A weights file's metadata (the safetensors header only; no tensors are read)."""
    from safetensors import safe_open

    with safe_open(path, "pt") as f:
        return f.metadata() or {}


def copy_with_metadata(path: str, out: str, update: dict[str, str]) -> None:
    """Write ``path``'s tensors unchanged to ``out`` with its metadata updated by ``update``."""
    from safetensors import safe_open

    with safe_open(path, "pt") as f:
        meta = dict(f.metadata() or {})
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    save_file(tensors, out, metadata=meta | update)


def default_threshold(path: str) -> float:
    """The match threshold a weights file asks for (`match_threshold` metadata, calibrated on
    validation by train/pick.py), else DEFAULT_THRESHOLD; the Rust engine reads the same."""
    return float(file_metadata(path).get("match_threshold", DEFAULT_THRESHOLD))


def load_model(path: str) -> MaKeGNN:
    cfg = Config.from_metadata(file_metadata(path))
    model = MaKeGNN(cfg)
    tensors = {k: v.float() for k, v in load_file(path).items()}
    missing, unexpected = model.load_state_dict(tensors, strict=False)
    missing = [m for m in missing if not m.endswith("num_batches_tracked")]
    if missing or unexpected:
        raise ValueError(f"weights do not fit the config: missing {missing}, unexpected {unexpected}")
    return model.eval()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint")
    ap.add_argument("out")
    ap.add_argument("--f16", action="store_true")
    ap.add_argument("--name", default="makegnn-rootsift")
    ap.add_argument("--version", default="0")
    args = ap.parse_args()
    ck = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    cfg = Config(**ck["config"])
    model = MaKeGNN(cfg)
    model.load_state_dict(ck["model"])
    extra = {"train_steps": str(ck.get("step", 0))}
    save_model(model.eval(), args.out, f16=args.f16, name=args.name, version=args.version,
               extra=extra)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
