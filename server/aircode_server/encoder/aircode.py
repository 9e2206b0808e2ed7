"""AirCode object encoder: key-point graph -> graph attention -> sparsity layer -> descriptor.

Follows Xu et al., "AirCode: A Robust Object Encoding Method" (RA-L 2022); see
/work/shared/AIRCODE.md for the method facts this module implements.

Objects of a batch are padded into one tensor with a key-point mask. Every per-node
layer (and therefore every BatchNorm) runs on the gathered real key-points only, and
the attention masks padded keys, so a padded batch gives the same descriptors as
encoding the objects one by one, and padding never enters the BatchNorm statistics.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn


def _check_shape(name: str, tensor: torch.Tensor, expected: tuple[int | None, ...]) -> None:
    """Raise ValueError naming the actual and expected shape (None = any size)."""
    actual = tuple(tensor.shape)
    ok = len(actual) == len(expected) and all(e is None or a == e for a, e in zip(actual, expected))
    if not ok:
        shown = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise ValueError(f"{name} has shape {actual}, expected {shown}")


def _mlp(widths: list[int], *, last_activation: bool) -> nn.Sequential:
    """Linear layers with BatchNorm + ReLU in between (and after the last one if asked)."""
    layers: list[nn.Module] = []
    for i in range(1, len(widths)):
        layers.append(nn.Linear(widths[i - 1], widths[i]))
        if i < len(widths) - 1 or last_activation:
            layers.append(nn.BatchNorm1d(widths[i]))
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class GraphAttentionLayer(nn.Module):
    """One SuperGlue-style self-attention layer over the key-points of each object.

    Per head: q, k, v = ReLU(Linear(N_n -> head_dim)) of x; A = softmax_rows(LeakyReLU_0.2(q k^T))
    over the real key-points of the same object; m = A v. Heads are concatenated, merged by
    ReLU(Linear(num_heads*head_dim -> head_dim)), and x <- MLP([x || m]) with widths
    N_n+head_dim -> N_n+head_dim -> N_n (BatchNorm + ReLU after each).
    """

    def __init__(self, node_dim: int, num_heads: int, head_dim: int):
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = head_dim
        # One fused Linear for all heads' q, k and v: the same maths as 3*num_heads separate
        # Linears (each output block is its own head's projection), one matmul instead of 12.
        self.qkv = nn.Linear(node_dim, 3 * num_heads * head_dim)
        self.merge = nn.Linear(num_heads * head_dim, head_dim)
        self.update = _mlp([node_dim + head_dim, node_dim + head_dim, node_dim], last_activation=True)

    def forward(self, nodes: torch.Tensor, mask: torch.Tensor, counts: list[int] | None = None) -> torch.Tensor:
        """nodes: (M, N_n) real key-points of all objects, object by object; mask: (B, N) bool -> (M, N_n).

        counts (key-points per object) switches to ragged attention: one small attention per
        object instead of one padded (B, H, N, N) product. Same maths; on a CPU it skips the
        padded work, which dominates when object sizes differ (cost sum n_i^2 vs B * max n^2).
        """
        qkv_flat = F.relu(self.qkv(nodes))  # (M, 3*H*Dh); per-node, so padding is never computed
        if counts is not None:
            messages = []
            for chunk in torch.split(qkv_flat, counts):
                q, k, v = chunk.view(-1, 3, self.num_heads, self.head_dim).permute(1, 2, 0, 3)  # (H, n, Dh)
                attention = torch.softmax(F.leaky_relu(q @ k.transpose(-1, -2), negative_slope=0.2), dim=-1)
                messages.append((attention @ v).transpose(0, 1).reshape(-1, self.num_heads * self.head_dim))
            message = torch.cat(messages, dim=0)
        else:
            batch, length = mask.shape
            qkv = qkv_flat.new_zeros(batch, length, qkv_flat.shape[-1])
            qkv[mask] = qkv_flat
            qkv = qkv.view(batch, length, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
            q, k, v = qkv[0], qkv[1], qkv[2]  # (B, H, N, Dh)
            scores = F.leaky_relu(q @ k.transpose(-1, -2), negative_slope=0.2)  # (B, H, N, N)
            scores = scores.masked_fill(~mask[:, None, None, :], float("-inf"))
            attention = torch.softmax(scores, dim=-1)
            message = (attention @ v).permute(0, 2, 1, 3).reshape(batch, length, self.num_heads * self.head_dim)
            message = message[mask]  # (M, H*Dh)
        message = F.relu(self.merge(message))  # (M, Dh)
        return self.update(torch.cat([nodes, message], dim=-1))


class AirCode(nn.Module):
    """AirCode object encoder over padded batches of key-point sets.

    forward(data) keys:
        descriptors: (B, N, descriptor_dim) float key-point descriptors d_i
        positions:   (B, N, 2) float key-point positions normalised to [-1, 1] by the object box
        mask:        (B, N) bool, True = real key-point (optional; default all real)
    returns:
        descriptor:  (B, output_dim) L2-normalised object descriptors D
        location:    (B, N, output_dim) location features x^L (zeros at padding), for the
                     sparse / dense training losses
    """

    default_conf: dict[str, Any] = {
        "descriptor_dim": 128,  # N_p: key-point descriptor size (128 RootSIFT, 256 SuperPoint)
        "position_widths": [4, 8, 16],  # position MLP 2 -> 4 -> 8 -> 16; last width is added to N_p
        "num_heads": 4,  # attention heads per graph layer
        "head_dim": 512,  # q/k/v width per head, also the merged message width
        "num_layers": 2,  # graph attention layers
        "output_dim": 2048,  # N_o: object descriptor size (must equal the store's dim)
    }

    def __init__(self, conf: dict[str, Any] | None = None, **kwargs: Any):
        super().__init__()
        merged = {**self.default_conf, **(conf or {}), **kwargs}
        unknown = set(merged) - set(self.default_conf)
        if unknown:
            raise ValueError(f"unknown AirCode conf keys {sorted(unknown)}; known: {sorted(self.default_conf)}")
        merged["position_widths"] = [int(w) for w in merged["position_widths"]]
        self.conf = merged
        descriptor_dim = int(merged["descriptor_dim"])
        position_dim = merged["position_widths"][-1]
        node_dim = descriptor_dim + position_dim  # N_n
        output_dim = int(merged["output_dim"])
        self.descriptor_dim = descriptor_dim
        self.node_dim = node_dim
        self.output_dim = output_dim

        self.position_encoder = _mlp([2, *merged["position_widths"]], last_activation=False)
        self.layers = nn.ModuleList(
            GraphAttentionLayer(node_dim, int(merged["num_heads"]), int(merged["head_dim"]))
            for _ in range(int(merged["num_layers"]))
        )
        self.graph_out = nn.Linear(node_dim, node_dim)
        self.location_1 = nn.Linear(node_dim, node_dim)
        self.location_2 = nn.Linear(node_dim, output_dim)
        self.content_1 = nn.Linear(node_dim, node_dim)
        self.content_2 = nn.Linear(node_dim, output_dim)
        self.output = nn.Linear(output_dim, output_dim)
        # None = ragged (per-object) attention on CPU, padded on other devices; True/False force
        # one (tests check both give the same result). Not part of conf: it does not change the maths.
        self.ragged_attention: bool | None = None

    def forward(self, data: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        descriptors = data["descriptors"]
        positions = data["positions"]
        if descriptors.dim() != 3:
            _check_shape("descriptors", descriptors, (None, None, self.descriptor_dim))
        batch, length = descriptors.shape[:2]
        _check_shape("descriptors", descriptors, (batch, length, self.descriptor_dim))
        _check_shape("positions", positions, (batch, length, 2))
        mask = data.get("mask")
        if mask is None:
            mask = torch.ones(batch, length, dtype=torch.bool, device=descriptors.device)
        _check_shape("mask", mask, (batch, length))
        mask = mask.bool()
        counts = mask.sum(dim=1)
        if batch == 0:
            raise ValueError("AirCode needs at least one object, got a batch of size 0")
        if bool((counts == 0).any()):
            empty = torch.nonzero(counts == 0).flatten().tolist()
            raise ValueError(f"objects {empty} have no key-points; AirCode needs at least one per object")

        # Gather real key-points: every per-node layer below runs on (M, *) only.
        pos_feature = F.normalize(self.position_encoder(positions[mask].float()), p=2, dim=-1)
        nodes = torch.cat([descriptors[mask].float(), pos_feature], dim=-1)  # (M, N_n)
        counts_list = counts.tolist()
        ragged = self.ragged_attention
        if ragged is None:
            # Padded attention wins on accelerators (one big kernel); ragged wins on CPUs.
            ragged = descriptors.device.type == "cpu"
        for layer in self.layers:
            nodes = layer(nodes, mask, counts_list if ragged else None)
        nodes = F.relu(self.graph_out(nodes))

        location = F.relu(self.location_2(F.relu(self.location_1(nodes))))  # (M, N_o)
        content = F.relu(self.content_2(F.relu(self.content_1(nodes))))
        object_index = torch.nonzero(mask, as_tuple=True)[0]
        pooled = location.new_zeros(batch, self.output_dim).index_add_(0, object_index, location * content)
        descriptor = F.normalize(self.output(pooled), p=2, dim=-1)

        location_padded = location.new_zeros(batch, length, self.output_dim)
        location_padded[mask] = location
        return {"descriptor": descriptor, "location": location_padded}

    @staticmethod
    def pad(
        sets: list[tuple[torch.Tensor, torch.Tensor]],
    ) -> dict[str, torch.Tensor]:
        """Pad [(positions (n_i,2), descriptors (n_i,D)), ...] into a forward() input dict."""
        if not sets:
            raise ValueError("AirCode.pad needs at least one key-point set")
        length = max(int(p.shape[0]) for p, _ in sets)
        dim = int(sets[0][1].shape[1]) if sets[0][1].dim() == 2 else -1
        batch = len(sets)
        ref = sets[0][1]
        positions = torch.zeros(batch, length, 2, dtype=torch.float32, device=ref.device)
        descriptors = torch.zeros(batch, length, max(dim, 0), dtype=torch.float32, device=ref.device)
        mask = torch.zeros(batch, length, dtype=torch.bool, device=ref.device)
        for i, (pos, desc) in enumerate(sets):
            n = int(pos.shape[0])
            _check_shape(f"positions[{i}]", pos, (n, 2))
            _check_shape(f"descriptors[{i}]", desc, (n, dim))
            positions[i, :n] = pos
            descriptors[i, :n] = desc
            mask[i, :n] = True
        return {"positions": positions, "descriptors": descriptors, "mask": mask}
