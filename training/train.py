#!/usr/bin/env python3
"""Train the corner detector on a `deep_ibvs dataset` folder and export ONNX.

    python training/train.py --data DATA --out models/corners.onnx [--epochs N] [--seed S]
    python training/train.py --data DATA --arch paper-vgg19 --vgg-weights vgg19.pth ...

The default architecture is `CornerNet` (model.py). `--arch paper-vgg19` is the
paper's recipe: VGG-19 with average pooling, dense linear head, MAE loss, Adam
at 1e-5, batch 16, validation split 0.1, x4 rotation/flip augmentation with
the labels permuted to match. ImageNet weights cannot be downloaded here:
pass a local state dict with --vgg-weights if you have one.
"""
import argparse
import json
import os
import random
import time

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

import preprocess as pp
from model import CornerNet, PaperVgg19Avg


def load_dataset(folder, limit=None):
    labels = [json.loads(l) for l in open(os.path.join(folder, "labels.jsonl")) if l.strip()]
    if limit:
        labels = labels[:limit]
    images, corners, visible, worlds = [], [], [], []
    for lab in tqdm(labels, desc=f"loading {folder}", unit="img"):
        bgr = cv2.imread(os.path.join(folder, lab["image"]), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SystemExit(f"cannot read {lab['image']}")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        x = pp.preprocess_rgb(rgb)
        # Keep uint8 in memory: (x * STD + MEAN) * 255 is exact.
        images.append(np.round((x * pp.STD + pp.MEAN) * 255).astype(np.uint8))
        w, h = lab["width"], lab["height"]
        corners.append(np.array(lab["corners"], dtype=np.float32) / np.array([w, h], dtype=np.float32))
        visible.append(np.array(lab["visible"], dtype=np.float32))
        worlds.append(lab["world"])
    return np.stack(images), np.stack(corners), np.stack(visible), worlds, labels


def to_input(batch_u8):
    x = torch.from_numpy(batch_u8).float() / 255.0
    return (x - pp.MEAN) / pp.STD


def gaussian_targets(coords, in_image, h, w, sigma=1.0):
    """Normalized Gaussian heatmaps centred on the labels (DSNT regularizer)."""
    xs = (torch.arange(w).float() + 0.5)
    ys = (torch.arange(h).float() + 0.5)
    cx = coords[..., 0] * w
    cy = coords[..., 1] * h
    gx = torch.exp(-((xs[None, None, :] - cx[..., None]) ** 2) / (2 * sigma**2))
    gy = torch.exp(-((ys[None, None, :] - cy[..., None]) ** 2) / (2 * sigma**2))
    g = gy[..., :, None] * gx[..., None, :]
    return g / g.sum(dim=(-1, -2), keepdim=True).clamp_min(1e-12)


def cornernet_loss(model, x, coords, vis, conf_weight=10.0):
    pred, conf, prob = model(x)
    in_image = ((coords >= 0) & (coords <= 1)).all(dim=-1).float()
    # Coordinates in full-image pixels (x 640, y 480) so the loss reads as px.
    scale = torch.tensor([640.0, 480.0])
    err = (pred - coords).abs() * scale
    coord_loss = (err.sum(-1) * in_image).sum() / in_image.sum().clamp_min(1)
    n, k, h, w = prob.shape
    target = gaussian_targets(coords.clamp(0, 1), in_image, h, w)
    m = 0.5 * (prob + target)
    js = 0.5 * (prob * (prob.clamp_min(1e-12) / m.clamp_min(1e-12)).log()).sum((-1, -2)) + 0.5 * (
        target * (target.clamp_min(1e-12) / m.clamp_min(1e-12)).log()
    ).sum((-1, -2))
    js_loss = (js * in_image).sum() / in_image.sum().clamp_min(1)
    conf_loss = F.binary_cross_entropy(conf.clamp(1e-6, 1 - 1e-6), vis)
    return coord_loss + 20.0 * js_loss + conf_weight * conf_loss, pred


# The paper's x4 augmentation: rotations by 90/180/270 deg and flips, with
# the corner labels permuted to keep "top-left first, clockwise" in the image.
def paper_augment(img, coords):
    k = random.randint(0, 3)
    if k == 1:  # horizontal flip: TL<->TR, BL<->BR
        img = img[:, :, ::-1]
        coords = coords[[1, 0, 3, 2]].copy()
        coords[:, 0] = 1 - coords[:, 0]
    elif k == 2:  # vertical flip: TL<->BL, TR<->BR
        img = img[:, ::-1, :]
        coords = coords[[3, 2, 1, 0]].copy()
        coords[:, 1] = 1 - coords[:, 1]
    elif k == 3:  # 180 deg: TL<->BR, TR<->BL
        img = img[:, ::-1, ::-1]
        coords = coords[[2, 3, 0, 1]].copy()
        coords = 1 - coords
    return np.ascontiguousarray(img), coords


def evaluate(model, images, corners, visible, worlds, arch, batch=64):
    model.eval()
    preds = []
    with torch.no_grad():
        for i in range(0, len(images), batch):
            x = to_input(images[i : i + batch])
            if arch == "cornernet":
                p, _, _ = model(x)
            else:
                p = model(x).reshape(-1, 4, 2)
            preds.append(p.numpy())
    pred = np.concatenate(preds)
    px = np.abs(pred - corners) * np.array([640.0, 480.0])
    dist = np.sqrt((px**2).sum(-1))  # N x 4
    in_image = ((corners >= 0) & (corners <= 1)).all(-1)
    table = {}
    for wname in sorted(set(worlds)) + ["all"]:
        sel = np.array([w == wname or wname == "all" for w in worlds])
        d = dist[sel][in_image[sel]]
        frame_err = np.array([dist[i][in_image[i]].mean() for i in np.where(sel)[0] if in_image[i].any()])
        table[wname] = {
            "images": int(sel.sum()),
            "mean_px": float(d.mean()),
            "p95_px": float(np.percentile(d, 95)),
            "frames_over_10px": float((frame_err > 10).mean()),
        }
    return table


def export_onnx(model, path, arch, meta):
    model.eval()

    class Wrapped(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, x):
            if arch == "cornernet":
                c, conf, _ = self.m(x)
                return c, conf
            c = self.m(x).reshape(-1, 4, 2)
            return c, torch.ones(c.shape[0], 4)

    dummy = torch.zeros(1, 3, pp.INPUT_HEIGHT, pp.INPUT_WIDTH)
    torch.onnx.export(
        Wrapped(model), dummy, path, input_names=["image"], output_names=["corners", "confidence"],
        opset_version=17, dynamo=False,
    )
    import onnx

    m = onnx.load(path)
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, str(v)
    onnx.save(m, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, nargs="+", help="one or more dataset folders")
    ap.add_argument("--val-data", help="held-out dataset (other seed) for the accuracy table")
    ap.add_argument("--out", required=True)
    ap.add_argument("--arch", choices=["cornernet", "cornernet-lean", "cornernet-deepsep", "cornernet-slim", "paper-vgg19"],
                    default="cornernet",
                    help="cornernet-lean: the 40x30 fuse depthwise-separable (half the multiply-adds); "
                    "cornernet-deepsep: the fuse and the stride-1 3x3s at 1/8 and 1/16, nearest upsampling; "
                    "cornernet-slim: every stride-1 3x3 depthwise-separable (a quarter)")
    ap.add_argument("--vgg-weights")
    ap.add_argument("--conf-weight", type=float, default=10.0, help="weight of the confidence loss")
    ap.add_argument("--conf-head", choices=["local", "pooled"], default="local",
                    help="CornerNet confidence: read at each corner (local) or from pooled features (pooled)")
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--save-state", help="also save the PyTorch state dict here")
    ap.add_argument("--limit", type=int)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--time-limit-min", type=float, default=None, help="stop after this many minutes")
    args = ap.parse_args()

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)

    parts = [load_dataset(d, args.limit) for d in args.data]
    images = np.concatenate([p[0] for p in parts])
    corners = np.concatenate([p[1] for p in parts])
    visible = np.concatenate([p[2] for p in parts])
    worlds = [w for p in parts for w in p[3]]
    arch_name = args.arch
    # CornerNet's variants: (separable, upsample) of model.CornerNet.
    variants = {
        "cornernet": ("none", "bilinear"),
        "cornernet-lean": ("fuse", "bilinear"),
        "cornernet-deepsep": ("deep", "nearest"),
        "cornernet-slim": ("all", "bilinear"),
    }
    if args.arch in variants:
        separable, upsample = variants[args.arch]
        args.arch = "cornernet"  # the same heads, losses and export
    if args.arch == "cornernet":
        model = CornerNet(conf_head=args.conf_head, separable=separable, upsample=upsample)
        batch, lr = args.batch, args.lr
    else:
        model = PaperVgg19Avg((pp.INPUT_HEIGHT, pp.INPUT_WIDTH))
        if args.vgg_weights:
            state = torch.load(args.vgg_weights, map_location="cpu")
            missing = model.load_state_dict({k: v for k, v in state.items() if k.startswith("features.")}, strict=False)
            print("loaded VGG-19 features;", missing)
            for p in model.features.parameters():
                p.requires_grad = False
        batch, lr = 16, 1e-5
    # Validation split 0.1 (the paper's) when no held-out set is given.
    idx = np.random.permutation(len(images))
    n_val = max(1, len(images) // 10)
    val_idx, train_idx = idx[:n_val], idx[n_val:]
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=lr)
    steps = args.epochs * max(1, len(train_idx) // batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps) if args.arch == "cornernet" else None
    start = time.time()
    for epoch in range(args.epochs):
        model.train()
        np.random.shuffle(train_idx)
        bar = tqdm(range(0, len(train_idx) - batch + 1, batch), desc=f"epoch {epoch + 1}/{args.epochs}", unit="batch")
        for b in bar:
            sel = train_idx[b : b + batch]
            imgs, cs = images[sel], corners[sel]
            if args.arch == "paper-vgg19":
                pairs = [paper_augment(i, c) for i, c in zip(imgs, cs)]
                imgs = np.stack([p[0] for p in pairs])
                cs = np.stack([p[1] for p in pairs])
            x = to_input(imgs)
            c = torch.from_numpy(cs)
            v = torch.from_numpy(visible[sel])
            if args.arch == "cornernet":
                loss, _ = cornernet_loss(model, x, c, v, args.conf_weight)
            else:
                loss = (model(x).reshape(-1, 4, 2) - c).abs().mean()  # MAE
            opt.zero_grad()
            loss.backward()
            opt.step()
            if sched is not None:
                sched.step()
            bar.set_postfix(loss=f"{loss.item():.3f}")
        val = evaluate(model, images[val_idx], corners[val_idx], visible[val_idx], [worlds[i] for i in val_idx], args.arch)
        print(f"epoch {epoch + 1}: validation mean {val['all']['mean_px']:.2f} px, p95 {val['all']['p95_px']:.2f} px", flush=True)
        if args.time_limit_min and (time.time() - start) / 60 > args.time_limit_min:
            print("time limit reached")
            break
    train_minutes = (time.time() - start) / 60
    meta = {
        "deep_ibvs.arch": arch_name,
        "deep_ibvs.input_width": pp.INPUT_WIDTH,
        "deep_ibvs.input_height": pp.INPUT_HEIGHT,
        "deep_ibvs.colour": "rgb",
        "deep_ibvs.equalize": "luma",
        "deep_ibvs.resize": "area",
        "deep_ibvs.mean": pp.MEAN,
        "deep_ibvs.std": pp.STD,
        "deep_ibvs.output": "corners[N,4,2] (x/width, y/height, target order TL,TR,BR,BL); confidence[N,4]",
        "deep_ibvs.seed": args.seed,
        "deep_ibvs.conf_head": args.conf_head,
        "deep_ibvs.train_images": len(train_idx),
        "deep_ibvs.train_minutes": f"{train_minutes:.1f}",
    }
    export_onnx(model, args.out, args.arch, meta)
    if args.save_state:
        torch.save(model.state_dict(), args.save_state)
    report = {"train_minutes": train_minutes, "validation": val}
    if args.val_data:
        vi, vc, vv, vw, _ = load_dataset(args.val_data)
        report["held_out"] = evaluate(model, vi, vc, vv, vw, args.arch)
    print(json.dumps(report, indent=2))
    with open(os.path.splitext(args.out)[0] + ".report.json", "w") as f:
        json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
