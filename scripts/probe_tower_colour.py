"""Does the frozen vision tower f_enc keep an entity's colour? Linear probes on f_enc patch
features of coloured entities (box, ball) in views facing one (training houses): colour (6
classes) and category, every fifth view held out; and colour from the patch's mean RGB.
Usage: python scripts/probe_tower_colour.py DATA_ROOT N_VIEWS  (2026-12-18: data/embedded 600)."""
import math, sys
from pathlib import Path
import numpy as np, torch
from finevln.datasets.scenes import load_scene, COLORS
from finevln.envs.miniworld.views import semantic_from_ids, shared_renderer
from finevln.qa_pretraining import bank as gb
from finevln.qa_pretraining import pretrain as gp
torch.manual_seed(0)
root = Path(sys.argv[1]); n_views = int(sys.argv[2])
tower, _ = gp.load_tower_with_hash(root / "vision_tower")
env = shared_renderer(96, 96)
scenes = gb.split_scenes(root, "train")
rng = np.random.default_rng(0)
rgbs, labels = [], []  # labels: list of (view, patch, colour, category)
v = 0
for si, scene in enumerate(scenes):
    spec = load_scene(root, scene); env.load_scene(spec)
    free = env.grid(margin=0.05); cells = free.free_cells()
    ents = sorted(spec.entities, key=lambda e: e.entity_id)
    cats = [e.category for e in ents]
    for _ in range(n_views // len(scenes)):
        c = cells[int(rng.integers(len(cells)))]
        col = [e for e in ents if e.color]
        if not col: continue
        e = col[int(rng.integers(len(col)))]
        yaw = math.atan2(-(e.position[2] - c[1]), e.position[0] - c[0]) + math.radians(rng.uniform(-20, 20))
        rgb = env.set_pose(np.array([c[0], 0.0, c[1]]), yaw).rgb
        _, index = semantic_from_ids(env.render_ids(), cats)
        g = 8; ph = 96 // g
        for py in range(g):
            for px in range(g):
                blk = index[py*ph:(py+1)*ph, px*ph:(px+1)*ph].ravel()
                vals, cnt = np.unique(blk, return_counts=True)
                k = vals[cnt.argmax()]
                if 0 <= k < len(ents) and cnt.max() > 0.5 * blk.size and ents[k].color:
                    labels.append((v, py * g + px, COLORS.index(ents[k].color), ["box", "ball"].index(ents[k].category)))
        rgbs.append(rgb); v += 1
feats = tower.encode(np.stack(rgbs)).float()  # (V, 64, D)
lab = np.array(labels)
X = feats[lab[:, 0], lab[:, 1]]
X = (X - X.mean(0)) / (X.std(0) + 1e-6)
held = lab[:, 0] % 5 == 0
print(f"{v} views, {len(lab)} coloured-entity patches, {held.sum()} held out; colour counts {np.bincount(lab[:,2], minlength=6)}")
for name, col, k in (("colour", 2, 6), ("category box/ball", 3, 2)):
    y = torch.tensor(lab[:, col])
    lin = torch.nn.Linear(X.shape[1], k); opt = torch.optim.Adam(lin.parameters(), 1e-2, weight_decay=1e-4)
    tr = torch.tensor(~held)
    for _ in range(500):
        opt.zero_grad(); torch.nn.functional.cross_entropy(lin(X[tr]), y[tr]).backward(); opt.step()
    acc = float((lin(X[~tr]).argmax(-1) == y[~tr]).float().mean())
    maj = float(np.bincount(lab[held, col]).max() / held.sum())
    print(f"probe {name}: held-out accuracy {acc:.3f} (majority {maj:.3f})")
# the same probe on raw RGB patch means (what the pixels alone give)
R = torch.tensor(np.stack(rgbs)).float().reshape(v, 8, 12, 8, 12, 3).mean((2, 4)).reshape(v, 64, 3)[lab[:, 0], lab[:, 1]]
y = torch.tensor(lab[:, 2]); lin = torch.nn.Linear(3, 6); opt = torch.optim.Adam(lin.parameters(), 1e-2)
R = (R - R.mean(0)) / R.std(0); tr = torch.tensor(~held)
for _ in range(500):
    opt.zero_grad(); torch.nn.functional.cross_entropy(lin(R[tr]), y[tr]).backward(); opt.step()
print(f"probe colour from the patch's mean RGB: held-out accuracy {float((lin(R[~tr]).argmax(-1) == y[~tr]).float().mean()):.3f}")
