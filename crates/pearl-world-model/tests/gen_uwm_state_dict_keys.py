"""Regenerate tests/uwm_state_dict_keys.txt (state_dict names and shapes of UWM, paper config).

Not a checkpoint dump: there is no torch checkpoint here. The UWM part comes from UWM's own
code (WEIRDLabUW/unified-world-model @ 677560e, `models/`), instantiated on the meta device
with the LIBERO-90 config (configs/model/uwm.yaml + configs/train_uwm_robomimic.yaml:
num_registers 24, resnet backbone, no low-dim, no language, 2 views of 128 px, 2 frames,
action 16 x 7). diffusers is not installed, so its two uses are stubbed: DDIMScheduler (no
parameters) and the SDXL AutoencoderKL, whose keys are enumerated below by hand from
diffusers' AutoencoderKL structure (Encoder/Decoder with block_out_channels [128,256,512,512],
layers_per_block 2, mid-block attention with the current `to_q/to_k/to_v/to_out.0` names).

usage: python gen_uwm_state_dict_keys.py /path/with/uwm/models > uwm_state_dict_keys.txt
"""
import sys
import types

import torch
import torch.nn as nn
import torchvision

sys.path.insert(0, sys.argv[1])

# --- stubs for packages UWM imports but that are not installed here ---
class _Latent:
    def __init__(self, x):
        self.x = x

    def sample(self):
        return self.x


class _StubVAE(nn.Module):
    class config:
        scaling_factor = 0.13025

    def encode(self, x):
        n, _, h, w = x.shape
        return types.SimpleNamespace(latent_dist=_Latent(torch.zeros(n, 4, h // 8, w // 8)))


class _AutoencoderKL:
    @staticmethod
    def from_pretrained(name):
        assert name == "stabilityai/sdxl-vae"
        return _StubVAE()


class _DDIMScheduler:
    def __init__(self, **kw):
        self.kw = kw


diffusers = types.ModuleType("diffusers")
diffusers.AutoencoderKL = _AutoencoderKL
sched = types.ModuleType("diffusers.schedulers")
ddim = types.ModuleType("diffusers.schedulers.scheduling_ddim")
ddim.DDIMScheduler = _DDIMScheduler
sys.modules.update({"diffusers": diffusers, "diffusers.schedulers": sched,
                    "diffusers.schedulers.scheduling_ddim": ddim})
for m in ["timm", "transformers"]:
    mod = types.ModuleType(m)
    mod.CLIPModel = None
    sys.modules[m] = mod
_resnet18 = torchvision.models.resnet18
torchvision.models.resnet18 = lambda weights=None, **kw: _resnet18(weights=None, **kw)  # no download

from models.uwm import UWMObservationEncoder, UnifiedWorldModel  # noqa: E402

shape_meta = {"obs": {"agentview_rgb": {"shape": [128, 128, 3], "type": "rgb"},
                      "eye_in_hand_rgb": {"shape": [128, 128, 3], "type": "rgb"}},
              "action": {"shape": [7]}}
enc = UWMObservationEncoder(shape_meta=shape_meta, num_frames=2, embed_dim=768,
                            resize_shape=[240, 240], crop_shape=[224, 224], random_crop=True,
                            color_jitter=None, imagenet_norm=False, vision_backbone="resnet",
                            use_low_dim=False, use_language=False)
latent_shape = enc.latent_img_shape()  # real transform + stub VAE on CPU: (2, 4, 2, 28, 28)
assert latent_shape == (2, 4, 2, 28, 28), latent_shape
enc.latent_img_shape = lambda: latent_shape
with torch.device("meta"):
    model = UnifiedWorldModel(action_len=16, action_dim=7, obs_encoder=enc, embed_dim=768,
                              timestep_embed_dim=512, latent_patch_shape=(2, 4, 4), depth=12,
                              num_heads=12, mlp_ratio=4, qkv_bias=True, num_registers=24,
                              num_train_steps=100, num_inference_steps=10,
                              beta_schedule="squaredcos_cap_v2", clip_sample=True)
keys = {k: tuple(v.shape) for k, v in model.state_dict().items()}


# --- diffusers AutoencoderKL (SDXL VAE) keys, by hand ---
def resnet(p, cin, cout):
    out = {f"{p}.norm1.weight": (cin,), f"{p}.norm1.bias": (cin,),
           f"{p}.conv1.weight": (cout, cin, 3, 3), f"{p}.conv1.bias": (cout,),
           f"{p}.norm2.weight": (cout,), f"{p}.norm2.bias": (cout,),
           f"{p}.conv2.weight": (cout, cout, 3, 3), f"{p}.conv2.bias": (cout,)}
    if cin != cout:
        out[f"{p}.conv_shortcut.weight"] = (cout, cin, 1, 1)
        out[f"{p}.conv_shortcut.bias"] = (cout,)
    return out


def mid(p, c):
    out = resnet(f"{p}.resnets.0", c, c)
    out.update(resnet(f"{p}.resnets.1", c, c))
    a = f"{p}.attentions.0"
    out.update({f"{a}.group_norm.weight": (c,), f"{a}.group_norm.bias": (c,)})
    for n in ["to_q", "to_k", "to_v", "to_out.0"]:
        out.update({f"{a}.{n}.weight": (c, c), f"{a}.{n}.bias": (c,)})
    return out


def conv(p, cout, cin, k):
    return {f"{p}.weight": (cout, cin, k, k), f"{p}.bias": (cout,)}


ch, lpb, z = [128, 256, 512, 512], 2, 4
vae = {}
vae.update(conv("encoder.conv_in", ch[0], 3, 3))
for i, c in enumerate(ch):
    cin = ch[i - 1] if i > 0 else ch[0]
    for j in range(lpb):
        vae.update(resnet(f"encoder.down_blocks.{i}.resnets.{j}", cin if j == 0 else c, c))
    if i + 1 < len(ch):
        vae.update(conv(f"encoder.down_blocks.{i}.downsamplers.0.conv", c, c, 3))
vae.update(mid("encoder.mid_block", ch[-1]))
vae.update({"encoder.conv_norm_out.weight": (ch[-1],), "encoder.conv_norm_out.bias": (ch[-1],)})
vae.update(conv("encoder.conv_out", 2 * z, ch[-1], 3))
vae.update(conv("quant_conv", 2 * z, 2 * z, 1))
vae.update(conv("post_quant_conv", z, z, 1))
vae.update(conv("decoder.conv_in", ch[-1], z, 3))
vae.update(mid("decoder.mid_block", ch[-1]))
rev = ch[::-1]
for i, c in enumerate(rev):
    prev = rev[i - 1] if i > 0 else rev[0]
    for j in range(lpb + 1):
        vae.update(resnet(f"decoder.up_blocks.{i}.resnets.{j}", prev if j == 0 else c, c))
    if i + 1 < len(rev):
        vae.update(conv(f"decoder.up_blocks.{i}.upsamplers.0.conv", c, c, 3))
vae.update({"decoder.conv_norm_out.weight": (ch[0],), "decoder.conv_norm_out.bias": (ch[0],)})
vae.update(conv("decoder.conv_out", 3, ch[0], 3))
for k, v in vae.items():
    keys[f"obs_encoder.vae.vae.{k}"] = v

print("# UWM state_dict keys for the PearlVLA paper config (LIBERO-90 UWM), one per line: name shape.")
print("# DERIVED FROM READING/RUNNING THE CODE, NOT FROM A CHECKPOINT: generated by")
print("# gen_uwm_state_dict_keys.py from WEIRDLabUW/unified-world-model @ 677560e (models/) on the")
print("# meta device; obs_encoder.vae.vae.* enumerated by hand from diffusers' AutoencoderKL (SDXL).")
n = 0
for k in sorted(keys):
    s = keys[k]
    n += int(torch.tensor(s).prod().item()) if len(s) else 1
    print(k, ",".join(str(d) for d in s))
print(f"# {len(keys)} tensors, {n} scalars", file=sys.stderr)
