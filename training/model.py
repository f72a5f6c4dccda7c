"""Corner networks.

`CornerNet` (the default): a compact CNN, stride-4 heatmaps, one per corner,
decoded by a soft-argmax (DSNT), plus a visibility logit map per corner read
at the corner's own heatmap (its confidence). It
outputs coordinates normalized to [0, 1] of the image width and height.

`PaperVgg19Avg`: the paper's recipe for comparison (VGG-19 features with
average instead of max pooling, a dense head with a linear output of 8
values: the corners divided by the image's largest coordinate).
"""
import torch
import torch.nn as nn
import torch.nn.functional as F


def conv_bn(cin, cout, stride=1, dilation=1):
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


def separable_bn(cin, cout, stride=1, dilation=1):
    """A depthwise 3x3 then a pointwise 1x1 (MobileNet's block): about an
    eighth of a dense 3x3's multiply-adds at these widths, which is what the
    lean network saves where the resolution is high (the 40x30 fuse)."""
    return nn.Sequential(
        nn.Conv2d(cin, cin, 3, stride, padding=dilation, dilation=dilation, groups=cin, bias=False),
        nn.BatchNorm2d(cin),
        nn.ReLU(inplace=True),
        nn.Conv2d(cin, cout, 1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class CornerNet(nn.Module):
    def __init__(self, width=32, conf_head="local", separable="none", upsample="bilinear"):
        super().__init__()
        self.conf_head = conf_head
        # The top-down pathway's 2x upsampling: "nearest" (`--arch
        # cornernet-deepsep`) is a copy where ONNX Runtime's bilinear
        # Resize of the 64 channels to 40x30 took nearly as long as a dense
        # 3x3 there; the fuse's 3x3s after it smooth the blocks out.
        assert upsample in ("bilinear", "nearest")
        self.upsample = upsample
        w = width
        # `separable`: which stride-1 3x3 convolutions are depthwise-
        # separable. "fuse" (`--arch cornernet-lean`): the two at 40x30
        # before the heatmaps, over half of the dense network's
        # multiply-adds; "deep" (`--arch cornernet-deepsep`): those and the
        # three at 1/8 and 1/16 (64 and 128 channels, where a depthwise
        # block loses least; over a quarter of the lean network's time in
        # ONNX Runtime's profile); "all" (`--arch
        # cornernet-slim`): every one, the strided ones staying dense
        # (they make the features).
        assert separable in ("none", "fuse", "deep", "all")
        block = separable_bn if separable == "all" else conv_bn
        deep_block = separable_bn if separable in ("deep", "all") else conv_bn
        fuse_block = conv_bn if separable == "none" else separable_bn
        self.stem = nn.Sequential(conv_bn(3, w // 2, 2), block(w // 2, w // 2))  # /2
        self.s2 = nn.Sequential(conv_bn(w // 2, w, 2), block(w, w))  # /4
        self.s3 = nn.Sequential(conv_bn(w, 2 * w, 2), deep_block(2 * w, 2 * w))  # /8
        self.s4 = nn.Sequential(
            conv_bn(2 * w, 4 * w, 2), deep_block(4 * w, 4 * w, dilation=2), deep_block(4 * w, 4 * w, dilation=4)
        )  # /16, wide receptive field: the whole target and its context
        self.lat3 = nn.Conv2d(2 * w, 2 * w, 1)
        self.lat2 = nn.Conv2d(w, 2 * w, 1)
        self.top = nn.Conv2d(4 * w, 2 * w, 1)
        self.fuse = nn.Sequential(fuse_block(2 * w, 2 * w), fuse_block(2 * w, 2 * w))
        self.heat = nn.Conv2d(2 * w, 4, 1)
        if conf_head == "pooled":
            # The first shipped model's head: confidence from pooled deep features.
            self.conf = nn.Linear(4 * w, 4)
        else:
            # Visibility logits per heatmap cell: the confidence of a corner is
            # read where the corner is (local evidence of occlusion or glare),
            # not from globally pooled features.
            self.vis = nn.Conv2d(2 * w, 4, 1)

    def up(self, x, like):
        if self.upsample == "nearest":
            return F.interpolate(x, size=like.shape[-2:], mode="nearest")
        return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=False)

    def forward(self, x):
        x = self.stem(x)
        c2 = self.s2(x)
        c3 = self.s3(c2)
        c4 = self.s4(c3)
        p3 = self.lat3(c3) + self.up(self.top(c4), c3)
        p2 = self.lat2(c2) + self.up(p3, c2)
        fused = self.fuse(p2)
        logits = self.heat(fused)  # N x 4 x H/4 x W/4
        n, k, h, w = logits.shape
        prob = torch.softmax(logits.reshape(n, k, h * w), dim=-1).reshape(n, k, h, w)
        # Pixel centres in normalized [0, 1] image coordinates.
        xs = (torch.arange(w, dtype=prob.dtype, device=prob.device) + 0.5) / w
        ys = (torch.arange(h, dtype=prob.dtype, device=prob.device) + 0.5) / h
        cx = (prob.sum(dim=2) * xs).sum(dim=-1)
        cy = (prob.sum(dim=3) * ys).sum(dim=-1)
        coords = torch.stack([cx, cy], dim=-1)  # N x 4 x 2
        if self.conf_head == "pooled":
            conf = torch.sigmoid(self.conf(c4.mean(dim=(2, 3))))
        else:
            conf = torch.sigmoid((prob * self.vis(fused)).sum(dim=(2, 3)))
        return coords, conf, prob


class PaperVgg19Avg(nn.Module):
    """VGG-19 with average pooling and a dense linear head (8 outputs)."""

    CFG = [64, 64, "P", 128, 128, "P", 256, 256, 256, 256, "P", 512, 512, 512, 512, "P", 512, 512, 512, 512, "P"]

    def __init__(self, input_size=(224, 224)):
        super().__init__()
        layers, c = [], 3
        for v in self.CFG:
            if v == "P":
                layers.append(nn.AvgPool2d(2))
            else:
                layers += [nn.Conv2d(c, v, 3, padding=1), nn.ReLU(inplace=True)]
                c = v
        self.features = nn.Sequential(*layers)
        h, w = input_size[0] // 32, input_size[1] // 32
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(512 * h * w, 256), nn.ReLU(inplace=True), nn.Linear(256, 8))

    def forward(self, x):
        return self.head(self.features(x))
