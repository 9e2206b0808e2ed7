"""AirCode object encoder: key-point graph -> graph attention -> sparsity layer -> descriptor.

Follows Xu et al., "AirCode: A Robust Object Encoding Method" (RA-L 2022); see
../shared/AIRCODE.md for the method facts this module implements.

Objects of a batch are padded into one tensor with a key-point mask. Every per-node
layer (and therefore every BatchNorm) runs on the gathered real key-points only, and
the attention masks padded keys, so a padded batch gives the same descriptors as
encoding the objects one by one, and padding never enters the BatchNorm statistics.
"""

from __future__ import annotations

import functools
import logging
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


@functools.lru_cache(maxsize=1)
def native_bf16() -> bool:
    """Whether this CPU computes bfloat16 matmuls natively (AVX512-BF16 or AMX) through oneDNN."""
    try:
        flags = open("/proc/cpuinfo").read()
    except OSError:
        flags = ""
    return ("avx512_bf16" in flags or "amx_bf16" in flags) and torch.backends.mkldnn.is_available()


def resolve_precision(setting: str) -> str:
    """``auto`` picks bf16 only where the CPU computes it natively; emulated bf16 is slower than fp32.

    An explicit "bf16" is kept, with a warning where the CPU emulates it: on an AVX2-only CPU
    (a 2-core AMD EPYC, ``python bench/train_precision.py``) a bf16 autocast training step of
    the shipped model on 24 objects took 31 s against 1.0 s in float32 (30-47x)."""
    if setting != "auto":
        if setting == "bf16" and not native_bf16():
            logging.getLogger("aircode_server").warning(
                "precision bf16 on a CPU without native bfloat16 (no avx512_bf16 / amx_bf16 in /proc/cpuinfo): "
                "emulated, many times slower than fp32 (a training step 30-47x, bench/train_precision.py); 'auto' picks fp32 here")
        return setting
    return "bf16" if native_bf16() else "fp32"


def _check_inputs(data: dict, descriptor_dim: int):
    """The forward inputs, shape-checked where one stage hands over to the next; the mask
    defaults to all key-points real. Returns (descriptors, positions, bool mask)."""
    descriptors = data["descriptors"]
    positions = data["positions"]
    if descriptors.dim() != 3:
        _check_shape("descriptors", descriptors, (None, None, descriptor_dim))
    batch, length = descriptors.shape[:2]
    _check_shape("descriptors", descriptors, (batch, length, descriptor_dim))
    _check_shape("positions", positions, (batch, length, 2))
    mask = data.get("mask")
    if mask is None:
        mask = torch.ones(batch, length, dtype=torch.bool, device=descriptors.device)
    _check_shape("mask", mask, (batch, length))
    return descriptors, positions, mask.bool()


def _check_shape(name: str, tensor: torch.Tensor, expected: tuple[int | None, ...]) -> None:
    """Raise ValueError naming the actual and expected shape (None = any size)."""
    actual = tuple(tensor.shape)
    ok = len(actual) == len(expected) and all(e is None or a == e for a, e in zip(actual, expected))
    if not ok:
        shown = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise ValueError(f"{name} has shape {actual}, expected {shown}")


POWER_EPSILON = 1e-6  # keeps the gradient of s^p finite at s = 0 (the sum is >= 0: ReLU products)


def power_normalise(pooled: torch.Tensor, power: float) -> torch.Tensor:
    """(s + eps)^p - eps^p per entry of the non-negative pooled sum; ``power`` 1 returns it as is."""
    if power == 1.0:
        return pooled
    return (pooled.clamp_min(0.0) + POWER_EPSILON).pow(power) - POWER_EPSILON**power


def signed_power(output: torch.Tensor, power: float) -> torch.Tensor:
    """sign(y) * ((|y| + eps)^a - eps^a) per entry of the output y before normalisation (the
    signed power after whitening of Jegou & Chum, ECCV 2012); ``power`` 1 returns it as is."""
    if power == 1.0:
        return output
    return output.sign() * ((output.abs() + POWER_EPSILON).pow(power) - POWER_EPSILON**power)


# Conf keys that change the maths without a tensor of their own, with their neutral values: at
# the neutral value a key is left out of ``conf`` (files made before it keep their bytes and
# ids); set, it joins the weights id's hash (weights._tensor_hash), in this order.
TENSORLESS_CONF = {"pool_power": 1.0, "output_power": 1.0, "centre_sigma": 0.0, "attention_radius": 0.0, "attention_k": 0.0}
MIN_CENTRE_SIGMA = 0.25  # below it a corner key-point's weight, exp(-4), would be near nothing


def valid_centre_sigma(sigma: float) -> bool:
    """Whether ``sigma`` is an allowed AirCode ``centre_sigma``: 0 (none) or finite and >= MIN_CENTRE_SIGMA."""
    return sigma == 0.0 or MIN_CENTRE_SIGMA <= sigma < float("inf")


def valid_attention_radius(radius: float) -> bool:
    """Whether ``radius`` is an allowed AirCode ``attention_radius``: 0 (global attention) or finite and > 0."""
    return radius == 0.0 or 0.0 < radius < float("inf")


def valid_attention_k(k: float) -> bool:
    """Whether ``k`` is an allowed AirCode ``attention_k``: 0 (every key-point) or a whole number >= 1."""
    return k == 0.0 or (1.0 <= k < float("inf") and float(k).is_integer())


def attention_neighbours(points: torch.Tensor, radius: float = 0.0, k: int = 0) -> torch.Tensor:
    """(..., n, 2) key-point positions of one object (or B equal-size objects) -> (..., n, n) bool:
    True where key-point j lies within ``radius`` of key-point i (0 = any distance) and among its
    ``k`` nearest (0 = all); i itself always."""
    distances = torch.cdist(points.float(), points.float())
    near = distances <= radius if radius else torch.ones_like(distances, dtype=torch.bool)
    n = distances.shape[-1]
    if k and k < n:
        nearest = torch.zeros_like(near).scatter_(-1, distances.topk(int(k), dim=-1, largest=False).indices, True)
        near &= nearest
    near |= torch.eye(n, dtype=torch.bool, device=near.device)
    return near


def whiten_frame_descriptors(
    descriptors: np.ndarray, whitening: tuple[np.ndarray, np.ndarray, np.ndarray] | None
) -> np.ndarray:
    """normalize(y - B (c * B^T y)), y = D - mu, for each row D of ``descriptors`` (n, D) given
    ``whitening`` = (mu (D,), B (D, k) orthonormal columns, c (k,)): the frame whitening
    P = I - B diag(c) B^T, the learned whitening's largest directions of view-to-view change
    scaled down by 1 - c. None: the rows as they are (float32 copy)."""
    rows = np.asarray(descriptors, np.float32)
    if whitening is None or rows.size == 0:
        return rows.copy()
    mean, basis, shrink = whitening
    if rows.ndim != 2 or rows.shape[1] != mean.shape[0]:
        raise ValueError(f"frame descriptors have shape {rows.shape}, expected (n, {mean.shape[0]})")
    y = rows.astype(np.float64) - mean
    y -= ((y @ basis) * shrink) @ basis.T
    return (y / np.maximum(np.linalg.norm(y, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def centre_weights(positions: torch.Tensor, object_index: torch.Tensor, counts: torch.Tensor, sigma: float) -> torch.Tensor:
    """(M,) pooling weights of key-points at ``positions`` (M, 2), in their object's box
    ([-1, 1] per axis): exp(-|p|^2 / (2 sigma^2)), rescaled per object (``object_index`` (M,),
    ``counts`` (B,)) to sum to its key-point count, so the pooled sum keeps its scale and a
    set at the box centre pools as without weights."""
    weights = torch.exp(positions.float().pow(2).sum(dim=-1) / (-2.0 * sigma * sigma))
    totals = weights.new_zeros(counts.shape[0]).index_add_(0, object_index, weights)
    return weights * (counts.float() / totals)[object_index]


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

    def forward(
        self, nodes: torch.Tensor, mask: torch.Tensor, counts: list[int] | None = None, neighbours: list[torch.Tensor] | None = None
    ) -> torch.Tensor:
        """nodes: (M, N_n) real key-points of all objects, object by object; mask: (B, N) bool -> (M, N_n).

        neighbours (AirCode conf ``attention_radius`` / ``attention_k``, ``attention_neighbours``): per
        object an (n_i, n_i) bool matrix of the key-points each one may attend to; None = all of its
        object's key-points.

        counts (key-points per object) switches to ragged attention: one small attention per
        object instead of one padded (B, H, N, N) product. Same maths; on a CPU it skips the
        padded work, which dominates when object sizes differ (cost sum n_i^2 vs B * max n^2).
        """
        qkv_flat = F.relu(self.qkv(nodes))  # (M, 3*H*Dh); per-node, so padding is never computed
        if counts is not None:
            messages = []
            for i, chunk in enumerate(torch.split(qkv_flat, counts)):
                q, k, v = chunk.view(-1, 3, self.num_heads, self.head_dim).permute(1, 2, 0, 3)  # (H, n, Dh)
                scores = F.leaky_relu(q @ k.transpose(-1, -2), negative_slope=0.2)
                if neighbours is not None:
                    scores = scores.masked_fill(~neighbours[i], float("-inf"))
                attention = torch.softmax(scores, dim=-1)
                messages.append((attention @ v).transpose(0, 1).reshape(-1, self.num_heads * self.head_dim))
            message = torch.cat(messages, dim=0)
        else:
            batch, length = mask.shape
            qkv = qkv_flat.new_zeros(batch, length, qkv_flat.shape[-1])
            qkv[mask] = qkv_flat
            qkv = qkv.view(batch, length, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
            q, k, v = qkv[0], qkv[1], qkv[2]  # (B, H, N, Dh)
            scores = F.leaky_relu(q @ k.transpose(-1, -2), negative_slope=0.2)  # (B, H, N, N)
            allowed = mask[:, None, None, :]
            if neighbours is not None:
                local = torch.ones(batch, length, length, dtype=torch.bool, device=mask.device)  # padded rows stay finite
                for i, near in enumerate(neighbours):
                    local[i, : near.shape[0], : near.shape[0]] = near
                allowed = allowed & local[:, None]
            scores = scores.masked_fill(~allowed, float("-inf"))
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
        output:      (B, output_dim) W_o * sum_i (x^L_i * x^C_i) + b_o, D before the output power
                     and normalisation (training/whiten.py fits a whitening of it)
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
        # Power-law normalisation of the pooled sum before W_o, each entry s -> s^p (Perronnin et
        # al., ECCV 2010; what VLAD and Fisher vectors do against bursty features). 1 = the paper's
        # plain sum, and then the key is left out of ``conf`` so earlier files keep their bytes.
        "pool_power": 1.0,
        # Signed power of the output y = W_o s + b_o before normalisation, each entry y ->
        # sign(y) |y|^a: after a learned whitening it evens out the whitened directions' weights
        # (Jegou & Chum, ECCV 2012). 1 = none, and then the key is left out of ``conf``.
        "output_power": 1.0,
        # Centre-weighted pooling: each key-point's x^L * x^C enters the sum weighted by
        # exp(-|p|^2 / (2 sigma^2)), p its position in the box (centre_weights): a detector's
        # box holds background and its neighbours' parts at its edges. 0 = none (the paper's
        # plain sum), and then the key is left out of ``conf``; else >= MIN_CENTRE_SIGMA.
        "centre_sigma": 0.0,
        # Local graph attention: each key-point attends only to the key-points within this radius
        # of it in the object's normalised [-1, 1] positions (itself always). 0 = every key-point of
        # its object (the paper's attention), and then the key is left out of ``conf``.
        "attention_radius": 0.0,
        # ... and only to its this many nearest key-points (itself included); 0 = all of them.
        "attention_k": 0.0,
        # Whole frames' own learned whitening (training/frame_whiten.py), applied to a region-less
        # frame's pooled descriptor only, objects untouched: D -> normalize(y - B (c * B^T y)),
        # y = D - mu, with the buffers frame_mean mu, frame_basis B (output_dim x rank, orthonormal)
        # and frame_shrink c (rank,) in [0, 1). 0 = none (no buffers), and then the key is left
        # out of ``conf`` so earlier files keep their bytes.
        "frame_whitening_rank": 0,
    }

    def __init__(self, conf: dict[str, Any] | None = None, **kwargs: Any):
        super().__init__()
        merged = {**self.default_conf, **(conf or {}), **kwargs}
        unknown = set(merged) - set(self.default_conf)
        if unknown:
            raise ValueError(f"unknown AirCode conf keys {sorted(unknown)}; known: {sorted(self.default_conf)}")
        merged["position_widths"] = [int(w) for w in merged["position_widths"]]
        powers = {key: float(merged.pop(key)) for key in TENSORLESS_CONF}
        for key in ("pool_power", "output_power"):
            if not 0.0 < powers[key] <= 1.0:
                raise ValueError(f"{key} must lie in (0, 1], got {powers[key]}")
        sigma = powers["centre_sigma"]
        if not valid_centre_sigma(sigma):
            raise ValueError(f"centre_sigma must be 0 (none) or a finite value >= {MIN_CENTRE_SIGMA}, got {sigma}")
        self.pool_power = powers["pool_power"]
        self.output_power = powers["output_power"]
        self.centre_sigma = sigma
        if not valid_attention_radius(powers["attention_radius"]):
            raise ValueError(f"attention_radius must be 0 (global attention) or finite and > 0, got {powers['attention_radius']}")
        self.attention_radius = powers["attention_radius"]
        if not valid_attention_k(powers["attention_k"]):
            raise ValueError(f"attention_k must be 0 (every key-point) or a whole number >= 1, got {powers['attention_k']}")
        self.attention_k = int(powers["attention_k"])
        rank = merged.pop("frame_whitening_rank")
        if isinstance(rank, bool) or not isinstance(rank, int) or not 0 <= rank <= int(merged["output_dim"]):
            raise ValueError(f"frame_whitening_rank must be an integer in [0, output_dim={merged['output_dim']}], got {rank!r}")
        self.frame_whitening_rank = rank
        self.conf = {**merged, **{k: v for k, v in powers.items() if v != TENSORLESS_CONF[k]},
                     **({"frame_whitening_rank": rank} if rank else {})}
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
        if rank:
            self.register_buffer("frame_mean", torch.zeros(output_dim))
            self.register_buffer("frame_basis", torch.zeros(output_dim, rank))
            self.register_buffer("frame_shrink", torch.zeros(rank))
        # None = ragged (per-object) attention on CPU, padded on other devices; True/False force
        # one (tests check both give the same result). Not part of conf: it does not change the maths.
        self.ragged_attention: bool | None = None

    def forward(self, data: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        descriptors, positions, mask = _check_inputs(data, self.descriptor_dim)
        batch, length = mask.shape
        counts = mask.sum(dim=1)
        if batch == 0:
            raise ValueError("AirCode needs at least one object, got a batch of size 0")
        if bool((counts == 0).any()):
            empty = torch.nonzero(counts == 0).flatten().tolist()
            raise ValueError(f"objects {empty} have no key-points; AirCode needs at least one per object")

        # Gather real key-points: every per-node layer below runs on (M, *) only.
        points = positions[mask].float()  # (M, 2), also the centre weight's input
        pos_feature = F.normalize(self.position_encoder(points), p=2, dim=-1)
        nodes = torch.cat([descriptors[mask].float(), pos_feature], dim=-1)  # (M, N_n)
        counts_list = counts.tolist()
        ragged = self.ragged_attention
        if ragged is None:
            # Padded attention wins on accelerators (one big kernel); ragged wins on CPUs.
            ragged = descriptors.device.type == "cpu"
        neighbours = None
        if self.attention_radius or self.attention_k:
            neighbours = [attention_neighbours(p, self.attention_radius, self.attention_k) for p in torch.split(points, counts_list)]
        for layer in self.layers:
            nodes = layer(nodes, mask, counts_list if ragged else None, neighbours)
        nodes = F.relu(self.graph_out(nodes))

        location = F.relu(self.location_2(F.relu(self.location_1(nodes))))  # (M, N_o)
        content = F.relu(self.content_2(F.relu(self.content_1(nodes))))
        object_index = torch.nonzero(mask, as_tuple=True)[0]
        # The sum runs in float32 also under bf16 autocast (training): a bf16 sum over
        # hundreds of key-points would lose the small contributions.
        products = location.float() * content.float()
        if self.centre_sigma:
            products = products * centre_weights(points, object_index, counts, self.centre_sigma)[:, None]
        pooled = products.new_zeros(batch, self.output_dim).index_add_(0, object_index, products)
        output = self.output(power_normalise(pooled, self.pool_power))
        descriptor = F.normalize(signed_power(output, self.output_power), p=2, dim=-1)

        location_padded = location.new_zeros(batch, length, self.output_dim)
        location_padded[mask] = location
        return {"descriptor": descriptor, "location": location_padded, "output": output}

    def frame_whitening(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(mu, B, c) of the whole frames' whitening as float64 arrays, None when there is none."""
        if not self.frame_whitening_rank:
            return None
        return tuple(t.detach().double().cpu().numpy() for t in (self.frame_mean, self.frame_basis, self.frame_shrink))

    def whiten_frames(self, descriptors: np.ndarray) -> np.ndarray:
        """Pooled whole-frame descriptors (n, output_dim) -> their whitened unit rows (a copy);
        unchanged without a frame whitening (conf ``frame_whitening_rank`` 0)."""
        return whiten_frame_descriptors(descriptors, self.frame_whitening())

    def optimize_for_inference(self, precision: str = "fp32") -> "AirCodeInference":
        """A frozen, fused, descriptor-only copy of this model in eval mode (see AirCodeInference).

        The copy is a snapshot: rebuild it after the weights change. This model is untouched
        (its state dict and training behaviour stay as they are).
        """
        return AirCodeInference(self, precision=precision)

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


PRECISIONS = ("fp32", "bf16", "int8")


def _folded_linear(linear: nn.Linear, norm: nn.BatchNorm1d | None = None) -> nn.Linear:
    """Copy of ``linear`` with an eval-mode BatchNorm that follows it folded into weight and bias."""
    weight = linear.weight.detach().double()
    bias = linear.bias.detach().double() if linear.bias is not None else weight.new_zeros(weight.shape[0])
    if norm is not None:
        # BN(z) = (z - mean) * gamma / sqrt(var + eps) + beta is affine in z, so it folds exactly
        # (float64 here, so the only rounding is the final cast).
        scale = norm.weight.detach().double() / torch.sqrt(norm.running_var.detach().double() + norm.eps)
        weight = weight * scale[:, None]
        bias = (bias - norm.running_mean.detach().double()) * scale + norm.bias.detach().double()
    out = nn.Linear(weight.shape[1], weight.shape[0])
    with torch.no_grad():
        out.weight.copy_(weight.float())
        out.bias.copy_(bias.float())
    return out.to(linear.weight.device)


def _fold_mlp(mlp: nn.Sequential) -> list[tuple[nn.Linear, bool]]:
    """[(Linear with BN folded in, ReLU after it?), ...] for an ``_mlp`` Sequential."""
    mods = list(mlp)
    out = []
    i = 0
    while i < len(mods):
        linear = mods[i]
        if not isinstance(linear, nn.Linear):
            raise TypeError(f"unexpected {type(linear).__name__} in MLP at {i}")
        norm = mods[i + 1] if i + 1 < len(mods) and isinstance(mods[i + 1], nn.BatchNorm1d) else None
        i += 2 if norm is not None else 1
        relu = i < len(mods) and isinstance(mods[i], nn.ReLU)
        i += 1 if relu else 0
        out.append((_folded_linear(linear, norm), relu))
    return out


def _fused_relu_linear_works(dtype: torch.dtype) -> bool:
    """Whether oneDNN's Linear + bias + ReLU op runs here and agrees with F.linear + ReLU."""
    try:
        gen = torch.Generator().manual_seed(0)
        x = torch.randn(7, 5, generator=gen).to(dtype)
        w = torch.randn(3, 5, generator=gen).to(dtype)
        b = torch.randn(3, generator=gen).to(dtype)
        out = torch.ops.mkldnn._linear_pointwise(x, w, b, "relu", [], "")
        return bool(torch.allclose(out.float(), F.relu(F.linear(x, w, b)).float(), atol=1e-2))
    except (AttributeError, RuntimeError, NotImplementedError):
        return False


def _relu_linear(x: torch.Tensor, linear: nn.Module, fused: bool) -> torch.Tensor:
    """ReLU(linear(x)); with ``fused`` one oneDNN call writes the output once (bias + ReLU as
    post-ops) instead of bias copy, GEMM and a separate ReLU pass over a large activation."""
    if fused and isinstance(linear, nn.Linear):
        return torch.ops.mkldnn._linear_pointwise(x, linear.weight, linear.bias, "relu", [], "")
    return torch.relu_(linear(x))


class _InferenceAttention(nn.Module):
    """Eval-mode GraphAttentionLayer: same maths, BatchNorm folded, no [x || m] concatenation.

    q, k and v of each head come from their own (N_n -> Dh) Linear: the outputs are then
    contiguous (M, Dh) blocks that the attention products read directly, where slicing heads
    out of one fused (M, 3*H*Dh) output made batched matmul copy q, k^T and v first.
    """

    def __init__(self, layer: GraphAttentionLayer):
        super().__init__()
        self.num_heads = layer.num_heads
        self.head_dim = layer.head_dim
        qkv = _folded_linear(layer.qkv)
        heads = []
        for block in range(3 * layer.num_heads):  # rows of qkv: [q | k | v], each [head 0 .. H-1]
            rows = slice(block * layer.head_dim, (block + 1) * layer.head_dim)
            head = nn.Linear(qkv.in_features, layer.head_dim)
            with torch.no_grad():
                head.weight.copy_(qkv.weight[rows])
                head.bias.copy_(qkv.bias[rows])
            heads.append(head)
        self.heads = nn.ModuleList(heads)
        self.merge = _folded_linear(layer.merge)
        (update_1, relu_1), (update_2, relu_2) = _fold_mlp(layer.update)
        if not (relu_1 and relu_2):
            raise TypeError("GraphAttentionLayer.update must end each Linear with BN + ReLU")
        node_dim = update_2.out_features
        # Linear([x || m]) = x W_x^T + m W_m^T + b: two matmuls into one output, and the
        # (M, N_n + Dh) concatenation is never built.
        self.update_nodes = nn.Linear(node_dim, update_1.out_features)
        self.update_message = nn.Linear(update_1.in_features - node_dim, update_1.out_features, bias=False)
        with torch.no_grad():
            self.update_nodes.weight.copy_(update_1.weight[:, :node_dim])
            self.update_nodes.bias.copy_(update_1.bias)
            self.update_message.weight.copy_(update_1.weight[:, node_dim:])
        self.update_out = update_2
        self.fused_relu = False  # set by AirCodeInference once it knows the compute dtype

    @staticmethod
    def _attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, blocked: torch.Tensor | None = None) -> torch.Tensor:
        """q, k, v: (B, n, Dh) of B objects with n key-points each -> messages (B, n, Dh);
        ``blocked`` (B, n, n) bool: the keys each query may not attend to (None = none)."""
        scores = F.leaky_relu_(torch.bmm(q, k.transpose(1, 2)), negative_slope=0.2)  # (B, n, n)
        if blocked is not None:
            scores.masked_fill_(blocked, float("-inf"))
        return torch.bmm(torch.softmax(scores, dim=-1), v)

    def forward(self, nodes: torch.Tensor, counts: list[int], neighbours: list[torch.Tensor] | None = None) -> torch.Tensor:
        """nodes: (M, N_n) key-points of all objects, object by object; counts: key-points per object;
        neighbours: as GraphAttentionLayer.forward's."""
        total, heads = nodes.shape[0], self.num_heads
        projections = [_relu_linear(nodes, head, self.fused_relu) for head in self.heads]  # 3H x (M, Dh)
        equal = len(set(counts)) == 1
        # The keys each query may not attend to, once for every head: (B, n, n), or one (1, n_i, n_i) per object.
        blocked: Any = [None] * len(counts)
        if neighbours is not None:
            blocked = ~torch.stack(neighbours) if equal else [~near[None] for near in neighbours]
        elif equal:
            blocked = None
        messages = []
        for h in range(heads):
            q, k, v = projections[h], projections[heads + h], projections[2 * heads + h]
            if equal:
                # Equal-size objects (always the case for one object): no padding, no mask,
                # one batched product for the whole frame.
                shape = (len(counts), counts[0], self.head_dim)
                messages.append(self._attend(q.view(shape), k.view(shape), v.view(shape), blocked).view(total, -1))
            else:
                parts = [
                    self._attend(qo[None], ko[None], vo[None], b)[0]
                    for qo, ko, vo, b in zip(torch.split(q, counts), torch.split(k, counts), torch.split(v, counts), blocked)
                ]
                messages.append(torch.cat(parts))
        if isinstance(self.merge, nn.Linear):
            # merge([m_0 .. m_H-1]) = sum_h m_h W_h^T + b: accumulate head by head instead of
            # concatenating the (M, H*Dh) messages first.
            blocks = self.merge.weight.split(self.head_dim, dim=1)
            merged = torch.addmm(self.merge.bias, messages[0], blocks[0].t())
            for message_h, block in zip(messages[1:], blocks[1:]):
                merged.addmm_(message_h, block.t())
            message = torch.relu_(merged)
        else:  # int8: one quantised Linear over the concatenated heads
            message = torch.relu_(self.merge(torch.cat(messages, dim=1)))  # (M, Dh)
        if isinstance(self.update_message, nn.Linear):
            hidden = torch.addmm(self.update_nodes(nodes), message, self.update_message.weight.t())
        else:  # int8: quantised Linear modules have no float weight to hand to addmm
            hidden = self.update_nodes(nodes).add_(self.update_message(message))
        return _relu_linear(torch.relu_(hidden), self.update_out, self.fused_relu)


class AirCodeInference(nn.Module):
    """Eval-mode AirCode for serving: descriptors only, BatchNorm folded, sparsity branches fused.

    Built by ``AirCode.optimize_for_inference(precision)`` from a snapshot of the weights.
    precision:
        "fp32": the same maths as ``AirCode.eval()`` (descriptor within float32 rounding).
        "bf16": per-node layers and attention in bfloat16 (fast on CPUs with AMX/AVX512-BF16);
                the sum over key-points, W_o and the normalisation stay float32.
        "int8": dynamically quantised int8 Linear layers (torch.ao), attention in float32.
    forward(data) takes the same keys as AirCode.forward and returns {"descriptor": (B, N_o)};
    encode_packed(positions, descriptors, counts) skips the padding altogether.
    """

    def __init__(self, model: AirCode, precision: str = "fp32"):
        super().__init__()
        if precision not in PRECISIONS:
            raise ValueError(f"unknown precision {precision!r}; known: {list(PRECISIONS)}")
        if precision == "int8" and model.output.weight.device.type != "cpu":
            raise ValueError(f"precision 'int8' (dynamic quantisation) runs on the CPU only, model is on {model.output.weight.device}")
        self.precision = precision
        self.descriptor_dim = model.descriptor_dim
        self.node_dim = model.node_dim
        self.output_dim = model.output_dim
        self.conf = dict(model.conf)
        self.pool_power = model.pool_power
        self.output_power = model.output_power
        self.centre_sigma = model.centre_sigma
        self.attention_radius = model.attention_radius
        self.attention_k = model.attention_k
        self.frame_whitening_rank = model.frame_whitening_rank
        self._frame_whitening = model.frame_whitening()
        position = _fold_mlp(model.position_encoder)
        self.position_encoder = nn.ModuleList(linear for linear, _ in position)
        self._position_relu = [relu for _, relu in position]
        self.layers = nn.ModuleList(_InferenceAttention(layer) for layer in model.layers)
        self.graph_out = _folded_linear(model.graph_out)
        # W_L1 and W_C1 read the same input: one (2*N_n, N_n) matmul.
        self.branch_1 = nn.Linear(model.node_dim, 2 * model.node_dim)
        with torch.no_grad():
            self.branch_1.weight.copy_(torch.cat([model.location_1.weight, model.content_1.weight]))
            self.branch_1.bias.copy_(torch.cat([model.location_1.bias, model.content_1.bias]))
        self.location_2 = _folded_linear(model.location_2)
        self.content_2 = _folded_linear(model.content_2)
        self.output = _folded_linear(model.output)
        self.to(model.output.weight.device)
        self.eval()
        self.requires_grad_(False)
        # The compute dtype of the graph and sparsity layers; the position MLP (2 -> 16, a few
        # hundred FLOPs per key-point) and the once-per-object W_o stay float32 in every mode.
        self.compute_dtype = torch.bfloat16 if precision == "bf16" else torch.float32
        if precision == "bf16":
            self.layers.to(torch.bfloat16)
            for module in (self.graph_out, self.branch_1, self.location_2, self.content_2):
                module.to(torch.bfloat16)
        elif precision == "int8":
            import warnings

            with warnings.catch_warnings():
                # torch 2.13 flags torch.ao quantisation as deprecated; it still works, and int8
                # is an opt-in mode whose accuracy the tests and bench/encoder.py check.
                warnings.simplefilter("ignore", UserWarning)
                warnings.simplefilter("ignore", DeprecationWarning)
                from torch.ao.quantization import quantize_dynamic

                for name in ("layers", "graph_out", "branch_1", "location_2", "content_2"):
                    setattr(self, name, quantize_dynamic(getattr(self, name), {nn.Linear}, dtype=torch.qint8))
        # oneDNN Linear + ReLU for the float modes when this torch build has it (checked, not assumed).
        on_cpu = model.output.weight.device.type == "cpu"  # oneDNN ops are CPU kernels
        self.fused_relu = precision != "int8" and on_cpu and _fused_relu_linear_works(self.compute_dtype)
        for layer in self.layers:
            layer.fused_relu = self.fused_relu

    def train(self, mode: bool = True) -> "AirCodeInference":
        if mode:
            raise RuntimeError("AirCodeInference is inference-only; train the AirCode it was built from")
        return super().train(False)

    def whiten_frames(self, descriptors: np.ndarray) -> np.ndarray:
        """As AirCode.whiten_frames, with the model's frame whitening as it was when copied."""
        return whiten_frame_descriptors(descriptors, self._frame_whitening)

    def encode_packed(
        self, positions: torch.Tensor, descriptors: torch.Tensor, counts: list[int], key: str = "descriptor"
    ) -> torch.Tensor:
        """positions (M, 2), descriptors (M, N_p) of all objects back to back; counts (B,) -> (B, N_o).

        ``key``: "descriptor" (the stored descriptor), or "output", W_o's output before the
        output power and the normalisation (``AirCode.forward``'s "output", what whitening fits)."""
        if key not in ("descriptor", "output"):
            raise ValueError(f"key must be 'descriptor' or 'output', got {key!r}")
        total = sum(counts)
        _check_shape("positions", positions, (total, 2))
        _check_shape("descriptors", descriptors, (total, self.descriptor_dim))
        if not counts:
            raise ValueError("AirCode needs at least one object, got a batch of size 0")
        if min(counts) < 1:
            empty = [i for i, c in enumerate(counts) if c < 1]
            raise ValueError(f"objects {empty} have no key-points; AirCode needs at least one per object")
        pos = positions.float()
        for linear, relu in zip(self.position_encoder, self._position_relu):
            pos = linear(pos)
            if relu:
                pos = torch.relu_(pos)
        pos = F.normalize(pos, p=2, dim=-1)
        nodes = torch.cat([descriptors.float(), pos], dim=-1).to(self.compute_dtype)  # (M, N_n)
        neighbours = None
        if self.attention_radius or self.attention_k:
            neighbours = [attention_neighbours(p, self.attention_radius, self.attention_k) for p in torch.split(positions, counts)]
        for layer in self.layers:
            nodes = layer(nodes, counts, neighbours)
        nodes = _relu_linear(nodes, self.graph_out, self.fused_relu)
        hidden = _relu_linear(nodes, self.branch_1, self.fused_relu)
        location = _relu_linear(hidden[:, : self.node_dim].contiguous(), self.location_2, self.fused_relu)  # x^L (M, N_o)
        content = _relu_linear(hidden[:, self.node_dim :].contiguous(), self.content_2, self.fused_relu)  # x^C
        products = location.mul_(content)
        if self.centre_sigma:
            sizes = torch.tensor(counts, device=products.device)
            owner = torch.repeat_interleave(torch.arange(len(counts), device=products.device), sizes)
            products.mul_(centre_weights(positions, owner, sizes, self.centre_sigma)[:, None].to(products.dtype))
        # torch's CPU sum accumulates bfloat16 in float32 and rounds once at the end; widening the
        # (M, N_o) products first would cost a full extra pass for no accuracy the bench can see.
        if len(set(counts)) == 1:
            pooled = products.view(len(counts), counts[0], -1).sum(dim=1)
        else:
            pooled = torch.stack([chunk.sum(dim=0) for chunk in torch.split(products, counts)])
        pooled = power_normalise(pooled.float(), self.pool_power)
        # The sum runs before W_o, so the 2048 x 2048 matmul happens once per object, not per key-point.
        output = self.output(pooled)
        if key == "output":
            return output
        return F.normalize(signed_power(output, self.output_power), p=2, dim=-1)

    def forward(self, data: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        descriptors, positions, mask = _check_inputs(data, self.descriptor_dim)
        counts = mask.sum(dim=1).tolist()
        return {"descriptor": self.encode_packed(positions[mask], descriptors[mask], counts)}
