"""Write the real-feature pair of the engine benchmark: OpenCV SIFT -> RootSIFT (train/data.py's
extractor, the shipped model's input) of Oxford graffiti 1 and 3 from the data directory, top
2048 keypoints by response, as benches/data/graf_rootsift_2048.safetensors (keypoints f32 in
pixels, descriptors f16, scores, image sizes). The benchmark takes the top n of each.

    python benches/make_features.py        # needs train/requirements.txt's packages
"""

import os
import sys

import cv2
import numpy as np
import torch
from safetensors.torch import save_file

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "train"))
import data as D  # noqa: E402

N = 2048
out = {}
for s, name in enumerate(["graf1.png", "graf3.png"]):
    gray = cv2.imread(os.path.join(D.DATA_ROOT, "dev", "graf", name), cv2.IMREAD_GRAYSCALE)
    k, d, r = D.extract(gray, N)
    order = np.argsort(-r, kind="stable")
    out[f"kpts{s}"] = torch.from_numpy(k[order].astype(np.float32))
    out[f"desc{s}"] = torch.from_numpy(d[order].astype(np.float16))
    out[f"scores{s}"] = torch.from_numpy((r[order] / max(float(r.max()), 1e-12)).astype(np.float32))
    out[f"size{s}"] = torch.tensor([gray.shape[1], gray.shape[0]], dtype=torch.float32)
    print(name, len(k), "keypoints", file=sys.stderr)
path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "graf_rootsift_2048.safetensors")
save_file(out, path, metadata={"source": "Oxford graffiti graf1.png, graf3.png; train/data.py extract"})
print("wrote", path, file=sys.stderr)
