"""SuperPoint key-point detector and descriptor (DeTone, Malisiewicz, Rabinovich, CVPRW 2018).

Our own implementation of the published architecture. The module names match the public
``superpoint_v1.pth`` state dict (conv1a ... convDb), so that file loads as is. No weights
ship with this project: pass a path to a state dict you are allowed to use.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from .errors import WeightsError


def _simple_nms(scores: torch.Tensor, radius: int) -> torch.Tensor:
    """Keep only local maxima within (2r+1)^2 windows; scores: (B, H, W)."""
    if radius <= 0:
        return scores

    def max_pool(x: torch.Tensor) -> torch.Tensor:
        return F.max_pool2d(x, kernel_size=2 * radius + 1, stride=1, padding=radius)

    zeros = torch.zeros_like(scores)
    max_mask = scores == max_pool(scores)
    # Two rounds recover maxima that were only suppressed by a neighbour that was itself suppressed.
    for _ in range(2):
        supp_mask = max_pool(max_mask.float()) > 0
        supp_scores = torch.where(supp_mask, zeros, scores)
        new_max_mask = supp_scores == max_pool(supp_scores)
        max_mask = max_mask | (new_max_mask & (~supp_mask))
    return torch.where(max_mask, scores, zeros)


class SuperPoint(nn.Module):
    """SuperPoint network with post-processing.

    forward(data) keys:
        image: (B, 1, H, W) float in [0, 1]
    returns lists of length B:
        keypoints:   [(N_b, 2) float32 [x, y] pixels]
        scores:      [(N_b,) float32 detector probabilities]
        descriptors: [(N_b, descriptor_dim) float32 L2-normalised]
    """

    default_conf: dict[str, Any] = {
        "descriptor_dim": 256,  # N_p; the public weights are 256-d
        "nms_radius": 4,  # pixels; non-maximum suppression window half-size
        "keypoint_threshold": 0.005,  # minimum detector probability of a kept key-point
        "max_keypoints": 2048,  # strongest key-points kept per image (-1 = all)
        "remove_borders": 4,  # pixels; detections this close to the border are dropped
    }
    cell = 8  # the encoder downsamples by 8; the detector predicts one 8x8 cell + dustbin per output pixel

    def __init__(self, conf: dict[str, Any] | None = None, **kwargs: Any):
        super().__init__()
        merged = {**self.default_conf, **(conf or {}), **kwargs}
        unknown = set(merged) - set(self.default_conf)
        if unknown:
            raise ValueError(f"unknown SuperPoint conf keys {sorted(unknown)}; known: {sorted(self.default_conf)}")
        self.conf = merged
        c1, c2, c3, c4, c5 = 64, 64, 128, 128, 256
        self.relu = nn.ReLU(inplace=True)
        self.pool = nn.MaxPool2d(kernel_size=2, stride=2)
        self.conv1a = nn.Conv2d(1, c1, kernel_size=3, stride=1, padding=1)
        self.conv1b = nn.Conv2d(c1, c1, kernel_size=3, stride=1, padding=1)
        self.conv2a = nn.Conv2d(c1, c2, kernel_size=3, stride=1, padding=1)
        self.conv2b = nn.Conv2d(c2, c2, kernel_size=3, stride=1, padding=1)
        self.conv3a = nn.Conv2d(c2, c3, kernel_size=3, stride=1, padding=1)
        self.conv3b = nn.Conv2d(c3, c3, kernel_size=3, stride=1, padding=1)
        self.conv4a = nn.Conv2d(c3, c4, kernel_size=3, stride=1, padding=1)
        self.conv4b = nn.Conv2d(c4, c4, kernel_size=3, stride=1, padding=1)
        self.convPa = nn.Conv2d(c4, c5, kernel_size=3, stride=1, padding=1)
        self.convPb = nn.Conv2d(c5, self.cell * self.cell + 1, kernel_size=1, stride=1, padding=0)
        self.convDa = nn.Conv2d(c4, c5, kernel_size=3, stride=1, padding=1)
        self.convDb = nn.Conv2d(c5, int(merged["descriptor_dim"]), kernel_size=1, stride=1, padding=0)

    def dense(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """image (B,1,H,W) -> (score map (B, H8*8, W8*8), descriptor map (B, D, H8, W8) L2-normalised)."""
        x = self.relu(self.conv1a(image))
        x = self.pool(self.relu(self.conv1b(x)))
        x = self.relu(self.conv2a(x))
        x = self.pool(self.relu(self.conv2b(x)))
        x = self.relu(self.conv3a(x))
        x = self.pool(self.relu(self.conv3b(x)))
        x = self.relu(self.conv4a(x))
        x = self.relu(self.conv4b(x))

        logits = self.convPb(self.relu(self.convPa(x)))  # (B, 65, H8, W8)
        probs = torch.softmax(logits, dim=1)[:, :-1]  # dustbin dropped after the softmax
        b, _, h8, w8 = probs.shape
        scores = F.pixel_shuffle(probs, self.cell).reshape(b, h8 * self.cell, w8 * self.cell)

        descriptors = self.convDb(self.relu(self.convDa(x)))
        return scores, F.normalize(descriptors, p=2, dim=1)

    def sample_descriptors(self, keypoints: torch.Tensor, descriptor_map: torch.Tensor) -> torch.Tensor:
        """Bilinear descriptors at pixel key-points; keypoints (N,2), descriptor_map (D,H8,W8) -> (N,D)."""
        _, h8, w8 = descriptor_map.shape
        # Cell j covers pixels [8j, 8j+8), its centre is 8j + 3.5; with align_corners=False a
        # descriptor-map pixel u sits at normalised (2u + 1) / W8 - 1.
        grid = torch.stack(
            [(keypoints[:, 0] + 0.5) / (w8 * self.cell) * 2 - 1, (keypoints[:, 1] + 0.5) / (h8 * self.cell) * 2 - 1],
            dim=-1,
        )
        sampled = F.grid_sample(
            descriptor_map[None], grid[None, None], mode="bilinear", padding_mode="border", align_corners=False
        )  # (1, D, 1, N)
        return F.normalize(sampled[0, :, 0].t(), p=2, dim=-1)

    def forward(self, data: dict[str, torch.Tensor]) -> dict[str, list[torch.Tensor]]:
        image = data["image"]
        if image.dim() != 4 or image.shape[1] != 1:
            raise ValueError(f"image has shape {tuple(image.shape)}, expected (B, 1, H, W)")
        if image.shape[2] < self.cell or image.shape[3] < self.cell:
            raise ValueError(f"image has shape {tuple(image.shape)}, expected H and W >= {self.cell}")
        scores, descriptor_maps = self.dense(image)
        scores = _simple_nms(scores, int(self.conf["nms_radius"]))
        border = int(self.conf["remove_borders"])
        if border > 0:
            scores[:, :border] = 0
            scores[:, :, :border] = 0
            scores[:, -border:] = 0
            scores[:, :, -border:] = 0

        out: dict[str, list[torch.Tensor]] = {"keypoints": [], "scores": [], "descriptors": []}
        threshold = float(self.conf["keypoint_threshold"])
        limit = int(self.conf["max_keypoints"])
        for score_map, descriptor_map in zip(scores, descriptor_maps):
            ys, xs = torch.nonzero(score_map > threshold, as_tuple=True)
            kp_scores = score_map[ys, xs]
            if 0 <= limit < kp_scores.numel():
                kp_scores, top = torch.topk(kp_scores, limit)
                ys, xs = ys[top], xs[top]
            keypoints = torch.stack([xs, ys], dim=-1).float()
            out["keypoints"].append(keypoints)
            out["scores"].append(kp_scores.float())
            out["descriptors"].append(self.sample_descriptors(keypoints, descriptor_map))
        return out


def load_superpoint(path: str | Path, **conf: Any) -> SuperPoint:
    """Build SuperPoint and load a state dict with the superpoint_v1.pth key names (eval mode)."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"SuperPoint weights file {path} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a bad file; all mean the same to the caller
        raise WeightsError(f"SuperPoint weights file {path} could not be read: {exc}") from exc
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightsError(f"SuperPoint weights file {path} is not a state dict of tensors")
    descriptor_weight = state.get("convDb.weight")
    if descriptor_weight is not None and "descriptor_dim" not in conf:
        conf["descriptor_dim"] = int(descriptor_weight.shape[0])
    model = SuperPoint(conf)
    expected = set(model.state_dict())
    missing, unexpected = sorted(expected - set(state)), sorted(set(state) - expected)
    if missing or unexpected:
        raise WeightsError(
            f"SuperPoint weights file {path} does not have the superpoint_v1.pth layout: "
            f"missing keys {missing}, unexpected keys {unexpected}"
        )
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:  # shape mismatch
        raise WeightsError(f"SuperPoint weights file {path} does not fit the architecture: {exc}") from exc
    return model.eval()
