"""Image metrics of generated subgoals against the true keyframes (used by `eval.subgoal_quality`).

- `mse`, `psnr`: on images scaled to [0, 1] (uint8 / 255);
- `ssim`: gaussian-window SSIM (Wang et al. 2004), written out in torch;
- `frechet_distance` / `fid`: the Fréchet distance between two Gaussians fitted to features,
  with `InceptionFeatures` (torchvision's Inception-v3 from a local state dict) for FID;
- `CLIPScorer`: CLIPScore (Hessel et al. 2021) of images vs texts with a local CLIP model.

Nothing here downloads anything: the Inception and CLIP weights are read from local paths only.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

#: PSNR's MSE floor: identical images score 10 log10(1 / 1e-10) = 100 dB instead of infinity.
MSE_FLOOR = 1e-10


def to_unit(images: torch.Tensor) -> torch.Tensor:
    """uint8 images -> float32 in [0, 1]; float images are returned as float32 unchanged."""
    return images.float() / 255.0 if images.dtype == torch.uint8 else images.float()


# ---------------------------------------------------------------------------------- pixels
def mse(a: torch.Tensor, b: torch.Tensor) -> float:
    """Mean squared error over every pixel, channel and view, images scaled to [0, 1]."""
    return float((to_unit(a) - to_unit(b)).pow(2).mean())


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    """10 log10(1 / MSE) in dB (peak 1 on [0, 1] images), the MSE floored at `MSE_FLOOR`."""
    return 10.0 * math.log10(1.0 / max(mse(a, b), MSE_FLOOR))


def gaussian_window(size: int, sigma: float) -> torch.Tensor:
    """The normalised 1-D gaussian of `size` taps (odd) and std `sigma`, float64."""
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-x.pow(2) / (2 * sigma ** 2))
    return g / g.sum()


def ssim(a: torch.Tensor, b: torch.Tensor, data_range: float = 1.0, window: int = 11, sigma: float = 1.5,
         k1: float = 0.01, k2: float = 0.03) -> torch.Tensor:
    """SSIM of images (..., C, H, W) (uint8, scaled to [0, 1], or float on [0, data_range]):
    local means, variances and covariance under a `window` x `window` gaussian (std `sigma`,
    separable, 'valid' positions only, no padding; the window shrinks to the largest odd size
    that fits a smaller image), SSIM map = (2 mu_a mu_b + C1)(2 s_ab + C2) / ((mu_a^2 + mu_b^2 + C1)
    (s_a^2 + s_b^2 + C2)) with C1 = (k1 L)^2, C2 = (k2 L)^2, averaged over positions and then
    over the C channels. Returns shape (...): e.g. (V,) for (V, 3, H, W) views. Computed in
    float64; symmetric in a and b, 1 for identical images."""
    if a.shape != b.shape or a.dim() < 3:
        raise ValueError(f"ssim needs two images of one shape (..., C, H, W), got {tuple(a.shape)} and "
                         f"{tuple(b.shape)}")
    if a.dtype == torch.uint8:
        a, b, data_range = to_unit(a), to_unit(b), 1.0
    lead, (c, h, w) = a.shape[:-3], a.shape[-3:]
    size = min(window, h, w)
    size -= 1 - size % 2  # odd
    g = gaussian_window(size, sigma).to(a.device)
    gx, gy = g.view(1, 1, 1, size), g.view(1, 1, size, 1)

    def blur(x):
        return F.conv2d(F.conv2d(x, gx), gy)

    x = a.reshape(-1, 1, h, w).double()
    y = b.reshape(-1, 1, h, w).double()
    mu_x, mu_y = blur(x), blur(y)
    var_x = blur(x * x) - mu_x * mu_x
    var_y = blur(y * y) - mu_y * mu_y
    cov = blur(x * y) - mu_x * mu_y
    c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
    smap = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x * mu_x + mu_y * mu_y + c1) * (var_x + var_y + c2))
    return smap.mean(dim=(-1, -2, -3)).reshape(*lead, c).mean(dim=-1).float()


# ---------------------------------------------------------------------------------- FID
def feature_statistics(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean (D,) and covariance (D, D) (unbiased, rows = samples) of features (N, D)."""
    f = np.asarray(features, dtype=np.float64)
    if f.ndim != 2 or f.shape[0] < 2:
        raise ValueError(f"features must be (N >= 2, D), got {f.shape}")
    return f.mean(axis=0), np.atleast_2d(np.cov(f, rowvar=False))


def frechet_distance(mu1: np.ndarray, sigma1: np.ndarray, mu2: np.ndarray, sigma2: np.ndarray,
                     eps: float = 1e-6) -> float:
    """Fréchet distance between N(mu1, sigma1) and N(mu2, sigma2):
    |mu1 - mu2|^2 + tr(sigma1 + sigma2 - 2 (sigma1 sigma2)^(1/2)), the matrix square root by
    `scipy.linalg.sqrtm` (its tiny imaginary part from rounding dropped); if that root is not
    finite (singular product, e.g. fewer samples than dimensions), eps * I is added to both
    covariances first (as pytorch-fid does)."""
    from scipy import linalg

    mu1, mu2 = np.atleast_1d(np.asarray(mu1, np.float64)), np.atleast_1d(np.asarray(mu2, np.float64))
    sigma1, sigma2 = np.atleast_2d(np.asarray(sigma1, np.float64)), np.atleast_2d(np.asarray(sigma2, np.float64))
    if mu1.shape != mu2.shape or sigma1.shape != sigma2.shape or sigma1.shape != (mu1.size, mu1.size):
        raise ValueError(f"mismatched statistics: mu {mu1.shape} {mu2.shape}, sigma {sigma1.shape} {sigma2.shape}")
    diff = mu1 - mu2
    covmean = linalg.sqrtm(sigma1 @ sigma2)
    if not np.isfinite(covmean).all():
        offset = np.eye(sigma1.shape[0]) * eps
        covmean = linalg.sqrtm((sigma1 + offset) @ (sigma2 + offset))
    if np.iscomplexobj(covmean):
        covmean = covmean.real
    return float(diff @ diff + np.trace(sigma1) + np.trace(sigma2) - 2.0 * np.trace(covmean))


def fid(features_a: np.ndarray, features_b: np.ndarray) -> float:
    """`frechet_distance` of the Gaussians fitted to two feature sets (N, D) and (M, D)."""
    return frechet_distance(*feature_statistics(features_a), *feature_statistics(features_b))


class InceptionFeatures:
    """2048-d pool features of torchvision's Inception-v3 (the logits layer removed), weights
    from a local state dict (e.g. torchvision's IMAGENET1K_V1 `inception_v3_google-*.pth`,
    saved beforehand; nothing is downloaded). Images are scaled to [0, 1], resized bilinearly
    to 299 x 299 and normalised with the ImageNet mean/std; `transform_input=True` as torchvision
    builds the model for those weights. These are not the TF-Inception features of the
    published FID (pytorch-fid), so values are comparable only with each other."""

    SIZE = 299
    MEAN = (0.485, 0.456, 0.406)
    STD = (0.229, 0.224, 0.225)

    def __init__(self, weights: str | Path, device: str | torch.device = "cpu"):
        try:
            from torchvision.models import inception_v3
        except ImportError:
            raise RuntimeError("FID (--fid-weights) needs torchvision's Inception-v3, and torchvision is not "
                               "installed in this environment (install the torchvision build that matches torch, "
                               "or leave out --fid-weights)") from None
        path = Path(weights)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no Inception-v3 state dict here (--fid-weights)")
        state = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(state, dict) and "state_dict" in state:
            state = state["state_dict"]
        aux = any(k.startswith("AuxLogits.") for k in state)
        model = inception_v3(weights=None, aux_logits=aux, init_weights=False, transform_input=True)
        model.load_state_dict(state)
        model.fc = torch.nn.Identity()
        self.model = model.to(device).eval()
        self.device = torch.device(device)

    @torch.no_grad()
    def __call__(self, images: torch.Tensor, batch_size: int = 32) -> np.ndarray:
        """Features (N, 2048) of images (N, 3, H, W) (uint8, or float in [0, 1])."""
        out = []
        mean = torch.tensor(self.MEAN, device=self.device).view(1, 3, 1, 1)
        std = torch.tensor(self.STD, device=self.device).view(1, 3, 1, 1)
        for i in range(0, len(images), batch_size):
            x = to_unit(images[i:i + batch_size]).to(self.device)
            x = F.interpolate(x, size=(self.SIZE, self.SIZE), mode="bilinear", align_corners=False)
            out.append(self.model((x - mean) / std).double().cpu().numpy())
        return np.concatenate(out)


# ---------------------------------------------------------------------------------- CLIPScore
class CLIPScorer:
    """CLIPScore = 100 * max(cos(E_image, E_text), 0) with a local `transformers` CLIP model
    (`CLIPModel.from_pretrained(path, local_files_only=True)` and its `CLIPProcessor`): the
    processor resizes / crops / normalises the image and tokenises the text (truncated to the
    model's text positions); E are the projected embeddings of `CLIPModel.forward`."""

    def __init__(self, path: str | Path, device: str | torch.device = "cpu"):
        from transformers import CLIPModel, CLIPProcessor

        path = Path(path)
        if not path.is_dir():
            raise FileNotFoundError(f"{path}: no CLIP model directory here (--clip; a save_pretrained directory)")
        self.model = CLIPModel.from_pretrained(path, local_files_only=True).to(device).eval()
        self.processor = CLIPProcessor.from_pretrained(path, local_files_only=True)
        self.max_length = int(self.model.config.text_config.max_position_embeddings)
        self.device = torch.device(device)

    @torch.no_grad()
    def __call__(self, images: Sequence[torch.Tensor], texts: Sequence[str], batch_size: int = 32) -> list[float]:
        """One score per (image, text) pair: images uint8 (3, H, W), texts str, of one length."""
        if len(images) != len(texts):
            raise ValueError(f"{len(images)} images but {len(texts)} texts")
        scores: list[float] = []
        for i in range(0, len(images), batch_size):
            imgs = [np.ascontiguousarray(im.permute(1, 2, 0).cpu().numpy()) for im in images[i:i + batch_size]]
            inputs = self.processor(text=list(texts[i:i + batch_size]), images=imgs, return_tensors="pt",
                                    padding=True, truncation=True, max_length=self.max_length)
            inputs = {k: v.to(self.device) for k, v in inputs.items()}
            out = self.model(**inputs, return_dict=True)
            img = F.normalize(out.image_embeds.double(), dim=-1)
            txt = F.normalize(out.text_embeds.double(), dim=-1)
            scores += (100.0 * (img * txt).sum(-1).clamp(min=0)).tolist()
        return scores


__all__ = ["MSE_FLOOR", "CLIPScorer", "InceptionFeatures", "feature_statistics", "fid", "frechet_distance",
           "gaussian_window", "mse", "psnr", "ssim", "to_unit"]
