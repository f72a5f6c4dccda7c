"""The model's input pipeline, shared by training and evaluation.

It must match `src/perception` (Rust, OpenCV) exactly: resize to the model's
input with INTER_AREA, equalize the histogram of the luma (YCrCb's Y), then
scale to float as (x / 255 - MEAN) / STD, channels first (RGB).
"""
import cv2
import numpy as np

INPUT_WIDTH = 160
INPUT_HEIGHT = 120
MEAN = 0.5
STD = 0.25


def preprocess_rgb(rgb: np.ndarray) -> np.ndarray:
    """HxWx3 uint8 RGB -> 3xHxW float32, the network's input."""
    small = cv2.resize(rgb, (INPUT_WIDTH, INPUT_HEIGHT), interpolation=cv2.INTER_AREA)
    ycc = cv2.cvtColor(small, cv2.COLOR_RGB2YCrCb)
    ycc[:, :, 0] = cv2.equalizeHist(ycc[:, :, 0])
    eq = cv2.cvtColor(ycc, cv2.COLOR_YCrCb2RGB)
    x = (eq.astype(np.float32) / 255.0 - MEAN) / STD
    return np.ascontiguousarray(x.transpose(2, 0, 1))
