"""Write a (not committed, 45 MB) fixture for the ignored test `resnet_matches_uwm_pytorch`:
UWM's `get_resnet("resnet18", 768)` (models/common/vision.py: BatchNorm -> GroupNorm(C // 16, C)),
random weights (GroupNorm affine perturbed too), ImageNet-normalised input, eval forward.

usage: python gen_resnet_fixture.py /path/with/uwm/models /tmp/uwm_resnet.safetensors
then:  UWM_RESNET_FIXTURE=/tmp/uwm_resnet.safetensors cargo test -p pearl-world-model \
         --test dit_parity -- --ignored
"""
import sys
import types

import torch
from safetensors.torch import save_file

sys.path.insert(0, sys.argv[1])
sys.modules["timm"] = types.ModuleType("timm")
from models.common.vision import get_resnet, get_imagenet_norm  # noqa: E402

torch.manual_seed(0)
m = get_resnet("resnet18", 768, weights=None)
with torch.no_grad():
    for n, p in m.named_parameters():
        if "bn" in n or "downsample.1" in n:
            p.add_(0.1 * torch.randn_like(p))
m.eval()
x = torch.rand(2, 3, 64, 64)
with torch.no_grad():
    y = m(get_imagenet_norm(inplace=False)(x))
out = {f"obs_encoder.img_encoder.model.{k}": v.contiguous() for k, v in m.state_dict().items()}
out.update({"input": x, "output": y})
save_file(out, sys.argv[2])
