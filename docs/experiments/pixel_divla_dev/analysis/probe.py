"""Probe: can an object's table xy be read from the frozen encoder's cached tokens at the home
frame? Query = the object's category and colour word; per view attention over its K tokens, then
an MLP over the attended tokens (the token pointer's shape), over only their (u, v, score) (the
geometry pointer), over all tokens ("flat" in argv), an oracle token choice, and a cubic fit
from one view's (u, v). Train on data/variety_p24 (all but its last 40 episodes), test on those 40
and on cf_dev_p24. Usage: probe.py STEPS FOURIER_BANDS [flat]; PROBE_SEED=N for another seed."""
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch
from torch import nn

from divla_drake.data.poses import read_object_poses

torch.manual_seed(int(os.environ.get("PROBE_SEED", 0)))
torch.set_num_threads(1)
CATS = ["toy_car", "knit_glove", "stuffed_toy", "hex_key"]

def load(d):
    d = Path(d)
    z = np.load(next((d / "image_tokens").glob("*.npz")), allow_pickle=True)
    first = {}
    for i, f in enumerate(z["files"]):
        if f not in first:
            first[f] = i
    rows = []
    for line in open(d / "index.jsonl"):
        e = json.loads(line)
        if not e.get("ok") or e["file"] not in first:
            continue
        t, names, xyz = read_object_poses(d / e["file"])
        for o in e["objects"]:
            j = names.index(o["body"])
            colour = o["name"].replace("variety_", "").split("_")[0]
            rows.append((e["file"], z["tokens"][first[e["file"]]].astype(np.float32), CATS.index(o["category"]),
                         colour, xyz[0, j, :2]))
    return rows

train_all = load("/work/data/variety_p24")
files = sorted({r[0] for r in train_all})
test_files = set(files[-40:])
train = [r for r in train_all if r[0] not in test_files]
test = [r for r in train_all if r[0] in test_files]
cf = load("/work/data/cf_dev_p24")
colours = sorted({r[3] for r in train_all + cf})
print(len(train), len(test), len(cf), "objects;", len(colours), "colours")

def tensors(rows):
    tok = torch.tensor(np.stack([r[1] for r in rows]))
    cat = torch.tensor([r[2] for r in rows])
    col = torch.tensor([colours.index(r[3]) for r in rows])
    xy = torch.tensor(np.stack([r[4] for r in rows]), dtype=torch.float32)
    return tok, cat, col, xy

NF = int(sys.argv[2]) if len(sys.argv) > 2 else 6
def fourier(tok, n=None):
    n = NF if n is None else n
    if n == 0:
        return tok
    uv = tok[..., :2]
    f = 2.0 ** torch.arange(n) * np.pi
    a = uv[..., None] * f
    return torch.cat([tok, torch.sin(a).flatten(-2), torch.cos(a).flatten(-2)], -1)

class Pointer(nn.Module):
    def __init__(self, dt, V=3, w=128):
        super().__init__()
        self.q = nn.Sequential(nn.Embedding(4 * len(colours), w))
        self.k = nn.Linear(dt, w)
        self.mlp = nn.Sequential(nn.Linear(V * dt, 256), nn.GELU(), nn.Linear(256, 256), nn.GELU(), nn.Linear(256, 2))
    def forward(self, tok, cat, col):
        q = self.q(cat * len(colours) + col)  # (B, w)
        att = torch.softmax(torch.einsum("bvkw,bw->bvk", self.k(tok), q) / q.shape[-1] ** 0.5, -1)
        return self.mlp((att[..., None] * tok).sum(2).flatten(1))

class Flat(nn.Module):
    def __init__(self, dt, V=3, K=6):
        super().__init__()
        self.e = nn.Embedding(4 * len(colours), 32)
        self.mlp = nn.Sequential(nn.Linear(V * K * dt + 32, 256), nn.GELU(), nn.Linear(256, 256), nn.GELU(), nn.Linear(256, 2))
    def forward(self, tok, cat, col):
        return self.mlp(torch.cat([tok.flatten(1), self.e(cat * len(colours) + col)], 1))

tr, te, cft = tensors(train), tensors(test), tensors(cf)
mu = tr[3].mean(0)
for name, cls in (("pointer", Pointer),) + ((("flat", Flat),) if "flat" in sys.argv else ()):
    x_tr, x_te, x_cf = fourier(tr[0]), fourier(te[0]), fourier(cft[0])
    m = cls(x_tr.shape[-1])
    opt = torch.optim.AdamW(m.parameters(), 1e-3, weight_decay=1e-4)
    steps = int(sys.argv[1]) if len(sys.argv) > 1 else 3000
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        idx = torch.randint(len(train), (256,))
        loss = ((m(x_tr[idx], tr[1][idx], tr[2][idx]) - (tr[3][idx] - mu) * 10) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        def err(x, t, m=m):
            return 100 * torch.linalg.norm(m(x, t[1], t[2]) / 10 + mu - t[3], dim=1)
        e_tr, e_te, e_cf = err(x_tr, tr), err(x_te, te), err(x_cf, cft)
    print(f"{name}: median xy error cm train {e_tr.median():.2f}  held-out variety {e_te.median():.2f} "
          f"(within 1.5 cm {(e_te <= 1.5).float().mean():.0%})  cf_dev_p24 {e_cf.median():.2f} "
          f"(within 1.5 cm {(e_cf <= 1.5).float().mean():.0%})")

# Oracle selection: per view, the strongest token whose category argmax is the query's (score > 0.3),
# then an MLP from those tokens' (u, v) and presence flags only: is the regression or the choice the limit?
def pick(tok, cat):
    catscore = tok[..., 3:7]
    ok = (catscore.argmax(-1) == cat[:, None, None]) & (tok[..., 2] > 0.3)
    s = torch.where(ok, tok[..., 2], torch.full_like(tok[..., 2], -1.0))
    i = s.argmax(-1)  # (B, V)
    uv = torch.gather(tok[..., :2], 2, i[..., None, None].expand(-1, -1, 1, 2))[:, :, 0]
    present = ok.any(-1).float()
    return torch.cat([uv * present[..., None], present[..., None]], -1).flatten(1)  # (B, 9)

m = nn.Sequential(nn.Linear(9, 128), nn.GELU(), nn.Linear(128, 128), nn.GELU(), nn.Linear(128, 2))
opt = torch.optim.AdamW(m.parameters(), 1e-3, weight_decay=1e-4)
p_tr, p_te, p_cf = pick(tr[0], tr[1]), pick(te[0], te[1]), pick(cft[0], cft[1])
for _ in range(3000):
    idx = torch.randint(len(train), (256,))
    loss = ((m(p_tr[idx]) - (tr[3][idx] - mu) * 10) ** 2).mean()
    opt.zero_grad()
    loss.backward()
    opt.step()
with torch.no_grad():
    for nm, p, t in (("train", p_tr, tr), ("held-out", p_te, te), ("cf_dev_p24", p_cf, cft)):
        e = 100 * torch.linalg.norm(m(p) / 10 + mu - t[3], dim=1)
        both = p[:, [2, 5]].sum(1) == 2  # front and side both found it
        rows = {"train": train, "held-out": test, "cf_dev_p24": cf}[nm]
        uniq = torch.tensor([sum(r2[0] == r[0] and r2[2] == r[2] for r2 in rows) == 1 for r in rows])
        sel = both & uniq
        print(f"   unique category in its scene and seen by front+side {sel.float().mean():.0%}: median {e[sel].median():.2f} cm, within 1.5 {(e[sel] <= 1.5).float().mean():.0%}")
        print(f"oracle {nm}: median {e.median():.2f} cm, within 1.5 cm {(e <= 1.5).float().mean():.0%}; "
              f"seen by front+side {both.float().mean():.0%}: median {e[both].median():.2f}")

# Least squares from one view's picked (u, v) (quadratic features) to xy, clean samples only:
# the precision of the tokens' image points themselves.
def clean(rows, p, view):
    uniq = np.array([sum(r2[0] == r[0] and r2[2] == r[2] for r2 in rows) == 1 for r in rows])
    ok = uniq & (p[:, 3 * view + 2].numpy() == 1)
    uv = p[:, 3 * view:3 * view + 2].numpy()[ok]
    u, v = uv[:, 0], uv[:, 1]
    X = np.stack([np.ones_like(u), u, v, u * u, u * v, v * v, u**3, v**3, u*u*v, u*v*v], 1)
    return X, np.stack([r[4] for r in rows])[ok]
for view, vn in ((0, "front"), (1, "side"), (2, "wrist")):
    X, Y = clean(train, p_tr, view)
    W, *_ = np.linalg.lstsq(X, Y, rcond=None)
    e_tr = 100 * np.linalg.norm(X @ W - Y, axis=1)
    X2, Y2 = clean(cf + test, torch.cat([p_cf, p_te]), view)
    e2 = 100 * np.linalg.norm(X2 @ W - Y2, axis=1)
    print(f"{vn} (u,v) -> xy cubic fit: train median {np.median(e_tr):.2f} cm (n={len(Y)}), held-out {np.median(e2):.2f} cm (n={len(Y2)}), p90 {np.percentile(e2, 90):.2f}")

class GeoPointer(nn.Module):
    """The pointer, but its values are only each attended token's (u, v, score): the choice reads
    everything, the position readout only geometry."""
    def __init__(self, dt, w=128):
        super().__init__()
        self.q = nn.Embedding(4 * len(colours), w)
        self.k = nn.Linear(dt, w)
        self.mlp = nn.Sequential(nn.Linear(9, 128), nn.GELU(), nn.Linear(128, 128), nn.GELU(), nn.Linear(128, 2))
    def forward(self, tok, cat, col, raw):
        q = self.q(cat * len(colours) + col)
        att = torch.softmax(torch.einsum("bvkw,bw->bvk", self.k(tok), q) / q.shape[-1] ** 0.5, -1)
        return self.mlp((att[..., None] * raw[..., :3]).sum(2).flatten(1))

for nf in (0, 6):
    NF = nf
    x_tr, x_te, x_cf = fourier(tr[0]), fourier(te[0]), fourier(cft[0])
    m = GeoPointer(x_tr.shape[-1])
    opt = torch.optim.AdamW(m.parameters(), 1e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, 3000)
    for _ in range(3000):
        idx = torch.randint(len(train), (256,))
        loss = ((m(x_tr[idx], tr[1][idx], tr[2][idx], tr[0][idx]) - (tr[3][idx] - mu) * 10) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        for nm, x, t in (("train", x_tr, tr), ("held-out", x_te, te), ("cf_dev_p24", x_cf, cft)):
            e = 100 * torch.linalg.norm(m(x, t[1], t[2], t[0]) / 10 + mu - t[3], dim=1)
            print(f"geo-pointer keys fourier {nf} {nm}: median {e.median():.2f} cm, within 1.5 cm {(e <= 1.5).float().mean():.0%}")
