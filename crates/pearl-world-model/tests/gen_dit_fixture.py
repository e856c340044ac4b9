"""Regenerate tests/fixtures/uwm_dit_tiny.safetensors: UWM's own DualNoisePredictionNet
(WEIRDLabUW/unified-world-model @ 677560e, models/uwm/uwm.py) at a tiny width, every parameter
re-drawn from N(0, 0.1^2) (seed 0) so that adaLN and the head are not zero, one forward pass.

usage: python gen_dit_fixture.py /path/with/uwm/models out.safetensors
"""
import sys
import types

import torch
from safetensors.torch import save_file

sys.path.insert(0, sys.argv[1])
ddim = types.ModuleType("diffusers.schedulers.scheduling_ddim")
ddim.DDIMScheduler = object
sys.modules.update({"diffusers": types.ModuleType("diffusers"),
                    "diffusers.schedulers": types.ModuleType("diffusers.schedulers"),
                    "diffusers.schedulers.scheduling_ddim": ddim})
import importlib.util  # noqa: E402

# Import models/uwm/uwm.py without the package __init__ (which needs diffusers' AutoencoderKL).
spec = importlib.util.spec_from_file_location(
    "models.uwm.uwm", f"{sys.argv[1]}/models/uwm/uwm.py",
    submodule_search_locations=None)
pkg = types.ModuleType("models.uwm")
pkg.__path__ = [f"{sys.argv[1]}/models/uwm"]
sys.modules["models.uwm"] = pkg
oe = types.ModuleType("models.uwm.obs_encoder")
oe.UWMObservationEncoder = object
sys.modules["models.uwm.obs_encoder"] = oe
uwm = importlib.util.module_from_spec(spec)
spec.loader.exec_module(uwm)

torch.manual_seed(0)
net = uwm.DualNoisePredictionNet(global_cond_dim=24, image_shape=(2, 8, 8), patch_shape=(2, 4, 4),
                                 num_chans=4, num_views=2, action_len=2, action_dim=3,
                                 embed_dim=16, timestep_embed_dim=8, depth=2, num_heads=2,
                                 mlp_ratio=4, qkv_bias=True, num_registers=2).double()
with torch.no_grad():
    for p in net.parameters():
        p.normal_(0.0, 0.1)
net.eval()
cond = torch.randn(2, 24, dtype=torch.float64)
action = torch.randn(2, 2, 3, dtype=torch.float64)
next_obs = torch.randn(2, 2, 4, 2, 8, 8, dtype=torch.float64)
action_t = torch.tensor([90.0, 10.0], dtype=torch.float64)  # float64 so the embedding is f64
next_obs_t = torch.tensor([50.0, 99.0], dtype=torch.float64)
with torch.no_grad():
    a_pred, o_pred = net(cond, action, action_t, next_obs, next_obs_t)
out = {f"noise_pred_net.{k}": v.contiguous() for k, v in net.state_dict().items()}
out.update({"input.cond": cond, "input.action": action, "input.next_obs": next_obs,
            "input.action_t": action_t, "input.next_obs_t": next_obs_t,
            "output.action": a_pred, "output.next_obs": o_pred})
save_file(out, sys.argv[2])
print(len(out), "tensors", file=sys.stderr)
