"""Residual-phase pictures for TensorBoard, drawn with numpy and Pillow (the encoder TensorBoard's images use), so a
run needs no plotting library: a diverging colour map on a fixed scale, a colour bar in rad and a title line."""
from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw, ImageFont

# ColorBrewer RdBu, from -scale (blue) through white to +scale (red)
_DIVERGING = np.array([[5, 48, 97], [33, 102, 172], [67, 147, 195], [146, 197, 222], [209, 229, 240],
                       [247, 247, 247], [253, 219, 199], [244, 165, 130], [214, 96, 77], [178, 24, 43],
                       [103, 0, 31]], dtype=float)
_OUTSIDE = (200, 200, 200)        # pixels outside the pupil
MIN_WIDTH = 256                   # the map is enlarged (whole pixels) to at least this many pixels across


def diverging_colours(x: np.ndarray) -> np.ndarray:
    """RGB of x in [-1, 1] (clipped): piecewise-linear through the RdBu anchors. x [...] -> [..., 3] uint8."""
    t = (np.clip(x, -1.0, 1.0) + 1.0) / 2.0 * (len(_DIVERGING) - 1)
    i = np.minimum(t.astype(int), len(_DIVERGING) - 2)
    w = (t - i)[..., None]
    return np.rint((1 - w) * _DIVERGING[i] + w * _DIVERGING[i + 1]).astype(np.uint8)


def phase_picture(phase: np.ndarray, pupil: np.ndarray, scale: float, title: str) -> np.ndarray:
    """The phase [H, W] (rad) over the pupil [H, W] bool, coloured on [-scale, scale] (values beyond saturate), an
    H-tall colour bar labelled in rad at its right and ``title`` above. Returns [H', W', 3] uint8 (HWC)."""
    zoom = max(1, math.ceil(MIN_WIDTH / phase.shape[1]))
    rgb = diverging_colours(phase / scale)
    rgb[~pupil] = _OUTSIDE
    rgb = rgb.repeat(zoom, axis=0).repeat(zoom, axis=1)
    h, w = rgb.shape[:2]
    font = ImageFont.load_default()
    labels = [f"{scale:+.3g}", "0", f"{-scale:+.3g}", "rad"]
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    text_w = max(probe.textbbox((0, 0), s, font=font)[2] for s in labels)
    line_h = probe.textbbox((0, 0), "Ag", font=font)[3] + 4
    bar_x, bar_w = w + 8, 12
    canvas = Image.new("RGB", (max(bar_x + bar_w + 6 + text_w + 4, probe.textbbox((0, 0), title, font=font)[2] + 8),
                               line_h + h + 4), "white")
    canvas.paste(Image.fromarray(rgb), (0, line_h))
    bar = diverging_colours(np.linspace(1.0, -1.0, h))[:, None, :].repeat(bar_w, axis=1)
    canvas.paste(Image.fromarray(bar), (bar_x, line_h))
    draw = ImageDraw.Draw(canvas)
    draw.text((4, 2), title, fill="black", font=font)
    for label, y in zip(labels, (line_h, line_h + h // 2 - line_h // 2, line_h + h - line_h,
                                 line_h + h // 4 - line_h // 2)):
        draw.text((bar_x + bar_w + 6, y), label, fill="black", font=font)
    return np.asarray(canvas)
