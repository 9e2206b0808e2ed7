"""Save and load AirCode weights as one self-describing torch file.

The file is a dict:
    format:         "aircode-db-weights/1"
    weights_id:     "aircode-<keypoints><N_p>-<12 hex of sha256 over the stored tensors>"
                    (+ "-untrained" for weights that never saw a training step)
    keypoints:      key-points backend the model was trained on ("sift" | "superpoint")
    descriptor_dim: N_p
    conf:           AirCode conf
    trained:        bool
    model_card:     dict (data, steps, losses, metrics ... whatever training reports)
    state_dict:     weights in float16 (keeps the file < 25 MB), BatchNorm buffers in float32
The id is a hash of the stored tensors, so the same file always has the same id and a
descriptor stored under one id was made by exactly these weights.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from .aircode import TENSORLESS_CONF, AirCode
from .errors import WeightsError
from .keypoints import KEYPOINT_DIMS

FORMAT = "aircode-db-weights/1"
WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"

__all__ = ["WeightsError", "WeightsInfo", "save_weights", "load_weights", "default_weights_path", "weights_id_for"]


@dataclass
class WeightsInfo:
    id: str
    keypoints: str
    descriptor_dim: int
    trained: bool
    model_card: dict[str, Any] = field(default_factory=dict)
    conf: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None


def default_weights_path(keypoints: str = "sift") -> Path:
    """Where the shipped weights for a key-points backend live inside the package."""
    return WEIGHTS_DIR / f"aircode_{keypoints}.pt"


def _storable_state(model: AirCode) -> dict[str, torch.Tensor]:
    state = {}
    for key, tensor in model.state_dict().items():
        tensor = tensor.detach().cpu().clone()
        # BatchNorm running statistics may exceed float16 range and are tiny; keep them exact.
        is_buffer = key.endswith(("running_mean", "running_var", "num_batches_tracked"))
        if tensor.is_floating_point() and not is_buffer:
            tensor = tensor.to(torch.float16)
        state[key] = tensor.contiguous()
    return state


def _tensor_hash(state: dict[str, torch.Tensor], conf: dict[str, Any] | None = None) -> str:
    digest = hashlib.sha256()
    # Conf that changes the maths without a tensor of its own joins the hash (only when set, so
    # files made before it keep their ids): the same tensors with another power are other weights.
    for key, neutral in TENSORLESS_CONF.items():
        if conf and float(conf.get(key, neutral)) != neutral:
            digest.update(f"{key}={float(conf[key])!r}".encode())
    for key in sorted(state):
        tensor = state[key]
        digest.update(key.encode())
        digest.update(str(tensor.dtype).encode())
        digest.update(str(tuple(tensor.shape)).encode())
        digest.update(tensor.reshape(-1).contiguous().view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()[:12]


def _make_id(
    keypoints: str, descriptor_dim: int, state: dict[str, torch.Tensor], trained: bool, conf: dict[str, Any] | None = None
) -> str:
    suffix = "" if trained else "-untrained"
    return f"aircode-{keypoints}{descriptor_dim}-{_tensor_hash(state, conf)}{suffix}"


def as_stored(model: AirCode) -> AirCode:
    """A float32 copy of ``model`` in eval mode holding exactly what save_weights would store
    (float16 weights, exact BatchNorm statistics): what a server loading the file encodes with."""
    copy = AirCode(dict(model.conf))
    copy.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in _storable_state(model).items()})
    return copy.eval()


def card_training_option(card: dict[str, Any] | None, key: str) -> dict[str, Any]:
    """A model card's training option ``key`` (``view``, ``deformation``): its own, else that of
    the weights it was whitened from (``whitened_from.model_card``; whitening trains no views of
    its own), followed back to a card that has one; {} when none does."""
    while card:
        if card.get(key):
            return dict(card[key])
        card = (card.get("whitened_from") or {}).get("model_card")
    return {}


def card_validation_cap(card: dict[str, Any] | None) -> int | None:
    """The key-point cap per object a model card's thresholds were validated at: its training view's
    ``max_keypoints_per_object`` (as the trainer and ``aircode-db object-scales`` cut objects), None
    when the card does not say."""
    cap = card_training_option(card, "view").get("max_keypoints_per_object")
    return None if cap is None else int(cap)


def weights_id_for(model: AirCode, *, keypoints: str, trained: bool) -> str:
    """The id save_weights would give this model (used for in-memory untrained models too)."""
    return _make_id(keypoints, model.descriptor_dim, _storable_state(model), trained, dict(model.conf))


def _check_backend(keypoints: str, descriptor_dim: int) -> None:
    if keypoints not in KEYPOINT_DIMS:
        raise WeightsError(f"unknown key-points backend {keypoints!r}; known: {sorted(KEYPOINT_DIMS)}")
    if KEYPOINT_DIMS[keypoints] != descriptor_dim:
        raise WeightsError(
            f"key-points '{keypoints}' give N_p={KEYPOINT_DIMS[keypoints]} but the model takes N_p={descriptor_dim}"
        )


def save_weights(
    path: str | Path, model: AirCode, *, keypoints: str, model_card: dict[str, Any] | None = None, trained: bool
) -> str:
    """Write the model to ``path`` (parents created) and return its weights id."""
    _check_backend(keypoints, model.descriptor_dim)
    state = _storable_state(model)
    weights_id = _make_id(keypoints, model.descriptor_dim, state, trained, dict(model.conf))
    payload = {
        "format": FORMAT,
        "weights_id": weights_id,
        "keypoints": keypoints,
        "descriptor_dim": int(model.descriptor_dim),
        "conf": dict(model.conf),
        "trained": bool(trained),
        "model_card": dict(model_card or {}),
        "state_dict": state,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Write-then-rename: a server reading the default path never sees a half-written file.
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return weights_id


def load_weights(path: str | Path, *, keypoints: str | None = None) -> tuple[AirCode, WeightsInfo]:
    """Load weights written by save_weights; the model comes back float32 in eval mode.

    ``keypoints`` is the backend the caller is configured for; weights made for another
    backend (or another N_p) raise WeightsError instead of giving meaningless descriptors.
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"weights file {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, pickle error, ...: all mean "not a usable file"
        raise WeightsError(f"weights file {path} could not be read ({type(exc).__name__}: {exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise WeightsError(f"weights file {path} is not an aircode-db weights file (format {found!r}, expected {FORMAT!r})")
    try:
        file_keypoints = str(payload["keypoints"])
        descriptor_dim = int(payload["descriptor_dim"])
        conf = dict(payload["conf"])
        state = payload["state_dict"]
        trained = bool(payload["trained"])
        stored_id = str(payload["weights_id"])
    except (KeyError, TypeError, ValueError) as exc:
        raise WeightsError(f"weights file {path} lacks field {exc}") from exc
    if keypoints is not None and (keypoints != file_keypoints or KEYPOINT_DIMS.get(keypoints) != descriptor_dim):
        raise WeightsError(
            f"weights {path} were made for key-points '{file_keypoints}' (N_p={descriptor_dim}) but the server is "
            f"configured for '{keypoints}' (N_p={KEYPOINT_DIMS.get(keypoints, '?')})"
        )
    actual_id = _make_id(file_keypoints, descriptor_dim, state, trained, conf)
    if actual_id != stored_id:
        raise WeightsError(f"weights file {path} is corrupt: its tensors hash to {actual_id}, the file says {stored_id}")
    try:
        model = AirCode(conf)
    except (ValueError, TypeError) as exc:
        raise WeightsError(f"weights file {path} has an unusable model conf: {exc}") from exc
    if model.descriptor_dim != descriptor_dim:
        raise WeightsError(f"weights file {path} says N_p={descriptor_dim} but its conf builds N_p={model.descriptor_dim}")
    try:
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()}, strict=True)
    except RuntimeError as exc:
        raise WeightsError(f"weights file {path} does not fit the AirCode architecture: {exc}") from exc
    info = WeightsInfo(
        id=stored_id,
        keypoints=file_keypoints,
        descriptor_dim=descriptor_dim,
        trained=trained,
        model_card=dict(payload.get("model_card") or {}),
        conf=conf,
        path=path,
    )
    return model.eval(), info
