#!/usr/bin/env python3
"""Exports the paper's architecture (VGG-19 with average pooling and a dense
linear head, 224x224 input) with random weights to ONNX, for timing it
beside the shipped model (`deep_ibvs bench-perception --model ...`). The
weights are random: this file is for latency only, never for accuracy.

    python training/export_vgg19_avg.py --out .target/vgg19_avg_random.onnx
"""
import argparse
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(__file__))
from model import PaperVgg19Avg  # noqa: E402
from train import export_onnx  # noqa: E402
import preprocess as pp  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--size", type=int, nargs=2, default=[224, 224], metavar=("H", "W"))
    args = ap.parse_args()
    torch.manual_seed(0)
    model = PaperVgg19Avg(tuple(args.size))
    pp.INPUT_HEIGHT, pp.INPUT_WIDTH = args.size
    export_onnx(model, args.out, "paper-vgg19", {"deep_ibvs.arch": "paper-vgg19-avg (random weights, timing only)",
                                                  "deep_ibvs.mean": pp.MEAN, "deep_ibvs.std": pp.STD,
                                                  "deep_ibvs.equalize": "luma"})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
