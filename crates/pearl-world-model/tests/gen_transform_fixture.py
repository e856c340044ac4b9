"""Regenerate tests/fixtures/uwm_transform.safetensors: UWM's eval image transform on one
128 x 128 channel (torchvision Resize([240, 240]) on a float tensor, antialias default, then
center_crop(224), as in models/common/transforms.py ImageTransform + AutoRandomCrop.eval)."""
import sys

import torch
import torchvision.transforms.functional as ttf
from safetensors.torch import save_file
from torchvision.transforms import Resize

torch.manual_seed(0)
x = torch.rand(1, 1, 128, 128)
y = ttf.center_crop(img=Resize([240, 240])(x), output_size=(224, 224))
save_file({"input": x, "output": y.contiguous()}, sys.argv[1])
