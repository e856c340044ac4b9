"""Check that the real lerobot reads a dataset written by the Rust writer.

    cargo run -p pearl-data --example write_demo -- /tmp/demo_ds 64
    .venv-fixtures/bin/python tools/lerobot_fixture/check_rust_written.py /tmp/demo_ds

Prints episodes/frames, a few samples, and checks every parquet image exactly and every video
frame against the pattern write_demo paints (closer to its own frame than to its neighbours).
"""
import sys, numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("pearl/demo", root=sys.argv[1])
print("episodes", ds.num_episodes, "frames", ds.num_frames, "fps", ds.fps)
for i in [0, 5, 6, 13, 14, len(ds)-1]:
    x = ds[i]
    print(i, x["episode_index"].item(), x["frame_index"].item(), x["task"], tuple(x["observation.images.image"].shape), tuple(x["observation.images.wrist_image"].shape), x["action"][:3].numpy().round(3))
print("stats keys", sorted(ds.meta.stats.keys()))
S=64
def ideal(ep,t,cam):
    yy,xx=np.mgrid[0:S,0:S]
    return np.stack([(xx*4+t*9+cam*70)%256,(yy*4+ep*30)%256,(xx+yy)%256],-1).astype(np.float64)
errs=[]
for i in range(len(ds)):
    x=ds[i]; ep=x["episode_index"].item(); t=x["frame_index"].item()
    v=x["observation.images.wrist_image"].permute(1,2,0).numpy()*255
    own=np.abs(v-ideal(ep,t,1)).mean(); nb=[np.abs(v-ideal(ep,o,1)).mean() for o in (t-1,t+1) if 0<=o<ds.meta.episodes[ep]["length"]]
    errs.append((own, min(nb)))
    p=x["observation.images.image"].permute(1,2,0).numpy()*255
    assert np.abs(p-ideal(ep,t,0)).max()<1e-3
print("video MAE own frame max %.2f, min MAE to neighbour frames %.2f, own<neighbour for all: %s"%(max(e[0] for e in errs), min(e[1] for e in errs), all(e[0]<e[1] for e in errs)))
