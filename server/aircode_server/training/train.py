"""``aircode-db train``: train the AirCode graph + sparsity modules on instance-segmentation data.

Recipe (Xu et al. 2022, ../shared/AIRCODE.md): every batch image is seen twice, as is and
warped by a random homography with photometric noise (key-points re-detected on the warped
pixels, warped + noisy masks); the same object in both views is a positive, every other
object of the batch a negative. Loss = 0.5 positive + 1.0 hardest negative + 0.1 sparse +
10 dense (all configurable), RMSprop. All objects of a step (both views) go through one
padded forward pass.

Outputs in ``--out``: ``checkpoint_last.pt`` (every ``--checkpoint-every`` steps, resumable
with ``--resume``), ``checkpoint_best.pt`` (best validation AP), ``history.jsonl`` (one line
per step and per validation), ``training_curves.png`` (its losses, similarities and validation APs,
redrawn at every validation; training/curves.py). ``--export`` writes the best (or, without validation, the
last) weights with ``save_weights`` plus a JSON model card next to it.

Example::

    aircode-db train --data ../shared/datasets/coco128 --val-data ../shared/datasets/coco128::val2017 \
        --steps 300 --max-minutes 15 --threads 1 --out runs/coco128 \
        --export server/aircode_server/weights/aircode_sift.pt
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import platform
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import torch
from PIL import Image

from ..encoder.aircode import TENSORLESS_CONF, AirCode, resolve_precision
from ..encoder.keypoints import build_keypoint_extractor
from ..encoder.regions import (
    FRAME_POOLING_GRIDS,
    OBJECT_SCALES,
    describe_frame_pooling,
    frame_pooling_parts,
    parse_keypoint_conf,
)
from ..encoder.weights import WeightsError, WeightsInfo, load_weights, save_weights
from ..process_lock import FolderInUseError, lock_folder
from .augment import check_deformation_conf, check_homography_conf
from .data import DatasetError, ImageRecord, load_datasets, mirror_records
from .losses import aircode_loss
from .losses import default_conf as loss_defaults
from .validate import (
    add_object_scales_arg,
    build_validation_sets,
    mean_descriptor_baseline,
    record_object_scales,
    score_validation,
    validation_conf,
    validation_protocol,
)
from .views import (
    WHOLE_FRAME_INDEX,
    FeatureCache,
    ImageObjects,
    ObjectPair,
    WarpPool,
    object_pairs,
    usable_objects,
    view_conf,
    whole_frame_cut,
)

logger = logging.getLogger("aircode_server.training")
MODEL_DESCRIPTION = "AirCode (Xu et al., RA-L 2022), graph + sparsity modules"  # model cards' "model"

CHECKPOINT_FORMAT = "aircode-db-train-checkpoint/1"

RUN_LOCK_FILENAME = "train.lock"  # in the run folder (--out), held by the training process

train_conf: dict[str, Any] = {
    "steps": 300,  # total optimisation steps (a resumed run continues up to this number)
    "batch_images": 8,  # images per step; each gives its objects in two views
    "lr": 1e-4,  # RMSprop learning rate (authors' config; the paper says 1e-5)
    "lr_schedule": "constant",  # constant | cosine: lr -> lr_min over steps 0..steps (global step, so resume-safe)
    "lr_min": 1e-5,  # the cosine schedule's final learning rate
    "lr_cycle_start": 0,  # cosine: the step where the curve starts at lr (a warm restart for a resumed run)
    # Steps from lr_cycle_start over which lr rises linearly to its value (either schedule). A
    # fresh RMSprop's squared-gradient average starts at 0, so its first steps are ~10x too large
    # for weights that are already trained (--init-weights, a new optimizer).
    "lr_warmup": 0,
    "precision": "fp32",  # fp32 | bf16 (autocast matmuls to bfloat16; ~2x faster on AMX CPUs) | auto
    "weight_decay": 1e-5,  # RMSprop weight decay
    "grad_clip": 10.0,  # max gradient L2 norm (0 = off); guards against RMSprop blow-ups early on
    "seed": 0,  # seeds the model init, batch order, warps and mask noise
    "views_per_image": 3,  # warped views kept per image in the pool
    "warp_worker": True,  # refresh warped views in a background thread (else synchronously)
    "refresh_per_step": 4,  # new warped views computed per step (beyond the first fill)
    "val_every": 50,  # steps between validations (0 = only at the start and the end)
    "checkpoint_every": 25,  # steps between checkpoint_last.pt writes
    "max_minutes": None,  # wall-clock budget; stops cleanly (validate, checkpoint, export) before it
    # Stochastic weight averaging (Izmailov et al. 2018): from this global step on, the weights of
    # every validation (BatchNorm statistics as validated) join an equal-weight running average,
    # which export scores and ships when validation prefers it. None = off.
    "average_from": None,
    # Cross-batch memory (Wang et al., CVPR 2020): the descriptors of this many earlier steps are
    # extra negatives in the hardest-negative search (rows of the same image excluded: an earlier
    # view of the same object is no negative). 0 = off; the memory starts empty after --resume.
    "negative_memory": 0,
    # Hard negatives by category: each step, with this probability (an RNG stream of its own), the
    # batch's images are drawn from those holding a usable object of one category (uniform over the
    # categories with at least class_batch_min_images such images; an image and its mirror never
    # share such a batch), so a batch's hardest negatives are same-class objects and similar scenes,
    # as MOT's people and DAVIS's videos are; otherwise the usual random batch. 0 = off.
    "class_batches": 0.0,
    "class_batch_min_images": 4,
    # Whole frames trained as served: a whole-frame pair's descriptor in the loss is the normalised
    # sum of its encoder.regions.frame_pooling_sets (FRAME_POOLING_GRIDS), as the service pools a
    # region-less frame; the BatchNorm calibration batches are pooled the same way. False = one
    # set per frame (the frame's own key-points alone).
    "frame_pooling": False,
    # Top-level AirCode modules (e.g. "output") that keep their weights: no gradient, not in the
    # optimizer. Fine-tuning a whitened file with "output" frozen trains the layers before the
    # whitening through it, so the loss sees the descriptors the server will store. [] = train all.
    "frozen": [],
    # Keep every BatchNorm's running statistics as loaded: its layers normalise with them in
    # training too, and no recalibration runs. A fine-tune of a file whose statistics encode a
    # calibration (stage 22's position scale: the first position layer's weight times 1.25 against
    # statistics taken at 1) would otherwise renormalise it away at its first step.
    "freeze_batchnorm": False,
    "bn_batches": 8,  # forward-only batches that re-estimate BatchNorm statistics before validation / export
    "min_objects": 2,  # a step needs at least this many object pairs (negatives need 2)
    "model": {},  # AirCode conf overrides (descriptor_dim is set from the key-point backend)
    "loss": {},  # losses.default_conf overrides
    "view": {},  # views.view_conf overrides
    "validation": {},  # validate.validation_conf overrides
    # Image scales at which export also scores the exported objects on validation, recording their
    # match threshold on the card's object_scales (validate.record_object_scales), so that a server
    # describing objects at them (AIRCODE_OBJECT_SCALES) has a validated default min_score.
    # [1] = scale 1 alone: nothing recorded.
    "object_scales": list(OBJECT_SCALES),
    "object_keypoint_conf": None,  # and under these key-point conf overrides (None = encoder.regions.OBJECT_KEYPOINT_CONF)
    # Real camera paths (folders of frames in name order) whose frames train as whole-frame pairs
    # beside the warped ones: [[folder, stride], ...], every stride-th frame kept; frames kept
    # sequence_gaps[0]..[1] apart are a pair; each step, each path gives one pair with probability
    # sequence_probability (drawn from an RNG of its own, so the warped batches are those of the
    # same run without paths). [] = off.
    "sequence_pairs": [],
    "sequence_gaps": [1, 16],
    "sequence_probability": 0.5,
    "homography": None,  # augment.homography_conf overrides
    "photometric": None,  # augment.photometric_conf overrides
    "deformation": None,  # augment.deformation_conf overrides (a bend after the homography; off by default)
}


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (Path, str)):
        # str() also turns str subclasses (torch.__version__ is a TorchVersion) into plain
        # strings: torch.load(weights_only=True) refuses any other class in the weights file.
        return str(value)
    return value


class Trainer:
    """Owns the model, optimiser, data views and the step / validation / checkpoint logic."""

    def __init__(
        self,
        records: list[ImageRecord],
        *,
        extractor: Callable[[np.ndarray], dict[str, np.ndarray]],
        keypoints: str = "sift",
        val_records: list[ImageRecord] | None = None,
        conf: dict[str, Any] | None = None,
        out_dir: str | Path | None = None,
        cache_dir: str | Path | None = None,
        data_specs: dict[str, list[str]] | None = None,
    ):
        conf = {**train_conf, **(conf or {})}
        unknown = set(conf) - set(train_conf)
        if unknown:
            raise ValueError(f"unknown training conf keys {sorted(unknown)}; known: {sorted(train_conf)}")
        self.conf = conf
        self.keypoints = keypoints
        self.extractor = extractor
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.data_specs = data_specs or {}
        self.loss_conf = {**loss_defaults, **conf["loss"]}
        if conf["lr_schedule"] not in ("constant", "cosine"):
            raise ValueError(f"lr_schedule must be 'constant' or 'cosine', got {conf['lr_schedule']!r}")
        if conf["precision"] not in ("fp32", "bf16", "auto"):
            raise ValueError(f"precision must be 'fp32', 'bf16' or 'auto', got {conf['precision']!r}")
        # bf16 autocast runs the Linear layers in bfloat16 (AMX on recent Xeons); pooling,
        # normalisation and the losses stay float32.
        self.autocast = resolve_precision(conf["precision"]) == "bf16"

        torch.manual_seed(int(conf["seed"]))
        self.rng = np.random.default_rng(int(conf["seed"]))
        descriptor_dim = int(getattr(extractor, "descriptor_dim", 128))
        self.model = AirCode({**conf["model"], "descriptor_dim": descriptor_dim})
        self.model.train()
        modules = dict(self.model.named_children())
        unknown_frozen = sorted(set(conf["frozen"]) - set(modules))
        if unknown_frozen:
            raise ValueError(f"frozen names unknown AirCode modules {unknown_frozen}; known: {sorted(modules)}")
        for name in conf["frozen"]:
            modules[name].requires_grad_(False)
        self.trainable = [p for p in self.model.parameters() if p.requires_grad]  # all but the frozen modules
        if not self.trainable:
            raise ValueError(f"frozen {sorted(conf['frozen'])} leaves no weights to train")
        self.optimizer = torch.optim.RMSprop(self.trainable, lr=float(conf["lr"]), weight_decay=float(conf["weight_decay"]))
        self._train_mode()

        started = time.perf_counter()
        features = FeatureCache(extractor, self.cache_dir)
        images = [usable_objects(r, features(r), conf["view"]) for r in records]
        keep = [i for i, image in enumerate(images) if image.object_indices]
        if not keep:
            raise ValueError(f"none of the {len(records)} training images has an object with enough key-points")
        self.images: list[ImageObjects] = [images[i] for i in keep]
        self.num_train_images = len(records)
        self.num_train_images_mirrored = sum(1 for r in records if r.mirrored)
        self.pool = WarpPool(
            [image.record for image in self.images],
            extractor,
            views_per_image=int(conf["views_per_image"]),
            seed=int(conf["seed"]),
            cache_dir=self.cache_dir,
            homography_conf=conf["homography"],
            photometric_conf=conf["photometric"],
            deformation_conf=conf["deformation"],
        )
        self.sequences = load_camera_paths(conf["sequence_pairs"], features, conf["view"], conf["sequence_gaps"])
        # Its own stream: the warped batches stay those of the same run without camera paths.
        self.sequence_rng = np.random.default_rng([int(conf["seed"]), 7])
        if not 0.0 <= float(conf["class_batches"]) <= 1.0:
            raise ValueError(f"class_batches must lie in [0, 1], got {conf['class_batches']}")
        if int(conf["class_batch_min_images"]) < 2:
            raise ValueError(f"class_batch_min_images must be >= 2, got {conf['class_batch_min_images']}")
        self.class_images = category_images(self.images, int(conf["class_batch_min_images"]))
        if float(conf["class_batches"]) > 0 and not self.class_images:
            raise ClassBatchError(f"class_batches needs a category with at least {conf['class_batch_min_images']} "
                             "training images holding a usable object of it; the data has none")
        self.class_rng = np.random.default_rng([int(conf["seed"]), 11])
        self.setup_seconds = time.perf_counter() - started

        self.val_pairs: list[ObjectPair] = []
        self.val_box_pairs: list[ObjectPair] = []
        self.val_frame_pairs: list[ObjectPair] = []
        self.val_bent_pairs: list[ObjectPair] = []
        self.val_bent_box_pairs: list[ObjectPair] = []
        self.val_neighbour_box_pairs: list[ObjectPair] = []
        self.num_val_images = 0
        self.val_records: list[ImageRecord] = []  # those validation reads (object_scales at export)
        if val_records:
            self.num_val_images = len(val_records)
            (self.val_pairs, self.val_box_pairs, self.val_frame_pairs, self.val_bent_pairs,
             self.val_bent_box_pairs, self.val_neighbour_box_pairs) = build_validation_sets(
                val_records, extractor, cache_dir=self.cache_dir, view_conf=conf["view"], conf=conf["validation"]
            )
            cap = {**validation_conf, **conf["validation"]}["max_images"]
            self.val_records = list(val_records if cap is None else val_records[: int(cap)])
            if len(self.val_pairs) < 2:
                logger.warning("validation set gave only %d object pairs; validation is off", len(self.val_pairs))
                self.val_pairs = []

        self.initialized_from: dict[str, Any] | None = None
        self.step = 0
        self.epoch = 0
        self._order: list[int] = []
        self._cursor = 0
        self.history: list[dict[str, Any]] = []
        self.validations: list[dict[str, Any]] = []
        self.best: dict[str, Any] | None = None
        self.baseline: dict[str, Any] | None = None
        self.step_seconds: list[float] = []
        self._refresh_cursor = 0
        # {"state": averaged state dict, "steps": [the validated steps in it]}; see conf average_from.
        self.average: dict[str, Any] | None = None
        # [(descriptors (2n, D) detached, image index per row (2n,)), ...]; see conf negative_memory.
        self._memory: list[tuple[torch.Tensor, torch.Tensor]] = []

    def _train_mode(self) -> None:
        """Train mode, except frozen modules (and every BatchNorm under ``freeze_batchnorm``):
        their BatchNorm statistics stay as loaded."""
        self.model.train()
        for name in self.conf["frozen"]:
            getattr(self.model, name).eval()
        if self.conf["freeze_batchnorm"]:
            for module in self.model.modules():
                if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
                    module.eval()

    # ------------------------------------------------------------------ batches
    def _next_image(self) -> int:
        if self._cursor >= len(self._order):
            self._order = [int(i) for i in self.rng.permutation(len(self.images))]
            self._cursor = 0
            self.epoch += 1
        index = self._order[self._cursor]
        self._cursor += 1
        return index

    def _class_batch_images(self) -> list[int]:
        """This step's images of one category (conf class_batches), [] for a random batch."""
        if float(self.conf["class_batches"]) <= 0 or self.class_rng.random() >= float(self.conf["class_batches"]):
            return []
        categories = sorted(self.class_images)
        members = self.class_images[categories[int(self.class_rng.integers(len(categories)))]]
        chosen: list[int] = []
        sources: set[Path] = set()
        for index in self.class_rng.permutation(members):
            source = self.images[int(index)].record.path
            if source in sources:
                continue  # an image's mirror shows the same objects: no negative of them
            sources.add(source)
            chosen.append(int(index))
            if len(chosen) == int(self.conf["batch_images"]):
                break
        return chosen

    def sample_batch(self) -> list[ObjectPair]:
        """Object pairs of ``batch_images`` images (more images if too few objects survive): random
        ones from the epoch order, or under conf class_batches those of one category first."""
        pairs: list[ObjectPair] = []
        drawn = 0
        used: set[int] = set()
        limit = 4 * int(self.conf["batch_images"]) + len(self.images)
        chosen = self._class_batch_images()
        while (drawn < int(self.conf["batch_images"]) or len(pairs) < int(self.conf["min_objects"])) and drawn < limit:
            index = chosen.pop(0) if chosen else self._next_image()
            drawn += 1
            if index in used:
                continue  # across an epoch boundary: the same objects twice would be false negatives
            used.add(index)
            view = self.pool.get(index, self.rng)
            pairs.extend(object_pairs(index, self.images[index], view, self.rng, self.conf["view"]))
        # At most one pair per path (its frames show one place), under an index of its own: negative,
        # never a training image's, so two frames of one path are never each other's negatives.
        for number, path in enumerate(self.sequences):
            if self.sequence_rng.random() < float(self.conf["sequence_probability"]):
                i, j = path.pairs[int(self.sequence_rng.integers(len(path.pairs)))]
                pairs.append(ObjectPair(-1 - number, WHOLE_FRAME_INDEX, *path.frames[i], *path.frames[j]))
        return pairs

    # ------------------------------------------------------------------ one step
    def train_step(self) -> dict[str, float]:
        """One optimisation step; returns the loss parts (floats) and the step time."""
        started = time.perf_counter()
        pairs = self.sample_batch()
        if len(pairs) < int(self.conf["min_objects"]):
            raise RuntimeError(
                f"a batch gave {len(pairs)} object pairs, need {self.conf['min_objects']}; "
                "the data has too few objects with enough key-points in both views"
            )
        batch, groups = self._pack(pairs)
        data_seconds = time.perf_counter() - started

        self._train_mode()
        for group in self.optimizer.param_groups:
            group["lr"] = self.learning_rate(self.step)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.autocast):
            out = self.model(batch)
        n = len(pairs)
        descriptor = pool_descriptor_rows(out["descriptor"].float(), groups)  # (2n, D): [a; b]
        row_image = torch.tensor([p.image_index for p in pairs] * 2)
        memory = memory_excluded = None
        if self._memory:
            memory = torch.cat([m for m, _ in self._memory])
            memory_excluded = row_image[:, None] == torch.cat([i for _, i in self._memory])[None, :]
        parts = aircode_loss(descriptor[:n], descriptor[n:], out["location"].float(), batch["mask"], self.loss_conf,
                             not_negative=not_negatives(pairs), memory=memory, memory_excluded=memory_excluded)
        self.optimizer.zero_grad(set_to_none=True)
        parts["total"].backward()
        grad_norm = None
        if float(self.conf["grad_clip"]) > 0:
            grad_norm = float(torch.nn.utils.clip_grad_norm_(self.trainable, float(self.conf["grad_clip"])))
        self.optimizer.step()
        self.step += 1
        if int(self.conf["negative_memory"]) > 0:
            self._memory = [*self._memory, (descriptor.detach(), row_image)][-int(self.conf["negative_memory"]) :]

        if self.conf["warp_worker"]:
            self.pool.grant(int(self.conf["refresh_per_step"]))
        else:
            for _ in range(int(self.conf["refresh_per_step"])):
                self.pool.refresh(self._refresh_cursor % len(self.images))
                self._refresh_cursor += 1

        seconds = time.perf_counter() - started
        self.step_seconds.append(seconds)
        record = {k: float(v.detach()) for k, v in parts.items()}
        record.update(
            step=self.step,
            objects=n,
            keypoints=int(batch["mask"].sum()),
            padded_length=int(batch["mask"].shape[1]),
            seconds=seconds,
            data_seconds=data_seconds,
        )
        if grad_norm is not None:
            record["grad_norm"] = grad_norm
        self.history.append(record)
        self._append_log({"type": "step", **record})
        return record

    def _pack(self, pairs: list[ObjectPair]) -> tuple[dict[str, torch.Tensor], list[int] | None]:
        """The forward input of both views of ``pairs`` (every view a, then every view b) and the
        rows that pool into each pair's descriptor (``pool_descriptor_rows``): None = one row each;
        with ``frame_pooling`` a whole frame is its frame_pooling_sets, as served."""
        sides = [[(p.positions_a, p.descriptors_a) for p in pairs], [(p.positions_b, p.descriptors_b) for p in pairs]]
        grids = FRAME_POOLING_GRIDS if self.conf["frame_pooling"] else ()
        flags = [p.whole_frame for p in pairs]
        sets: list[tuple[np.ndarray, np.ndarray]] = []
        groups: list[int] = []
        for side in sides:
            parts, counts = frame_pooling_parts(side, flags, grids)
            sets.extend(parts)
            groups.extend(counts)
        batch = AirCode.pad([(torch.from_numpy(pos), torch.from_numpy(desc)) for pos, desc in sets])
        return batch, (groups if len(groups) != len(sets) else None)

    def learning_rate(self, step: int) -> float:
        """The learning rate of optimisation step ``step`` (0-based, global across resumes)."""
        lr = float(self.conf["lr"])
        start = int(self.conf["lr_cycle_start"])
        warmup = int(self.conf["lr_warmup"])
        scale = min(max((step - start + 1) / warmup, 0.0), 1.0) if warmup > 0 else 1.0
        if self.conf["lr_schedule"] == "constant":
            return lr * scale
        lr_min = float(self.conf["lr_min"])
        progress = min(max((step - start) / max(int(self.conf["steps"]) - start, 1), 0.0), 1.0)
        return scale * (lr_min + (lr - lr_min) * 0.5 * (1.0 + math.cos(math.pi * progress)))

    # ------------------------------------------------------------------ validation
    def recalibrate_batchnorm(self, num_batches: int | None = None) -> None:
        """Re-estimate BatchNorm running statistics for the current weights ("precise BN").

        The running statistics are an exponential average over past steps, taken while the
        weights moved; eval mode (validation, the server) then normalises with stale numbers,
        which drives the ReLU chains back into the collapsed state (measured: perfect
        separation in train mode, all similarities > 0.7 in eval mode after 30 steps). A
        plain average over a few forward-only batches with the final weights fixes that.
        """
        num_batches = int(self.conf["bn_batches"] if num_batches is None else num_batches)
        frozen = {id(m) for name in self.conf["frozen"] for m in getattr(self.model, name).modules()}
        norms = [m for m in self.model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm) and id(m) not in frozen]
        if num_batches <= 0 or not norms or self.step == 0 or self.conf["freeze_batchnorm"]:
            return
        # Own generator: calibration must not shift the training batch order (resume == straight run).
        rng = np.random.default_rng([int(self.conf["seed"]), 7919, self.step])
        momenta = [m.momentum for m in norms]
        for m in norms:
            m.reset_running_stats()
            m.momentum = None  # cumulative average over the calibration batches
        was_training = self.model.training
        self._train_mode()
        try:
            with torch.no_grad():
                for _ in range(num_batches):
                    size = min(int(self.conf["batch_images"]), len(self.images))
                    pairs: list[ObjectPair] = []
                    for index in rng.choice(len(self.images), size=size, replace=False):
                        view = self.pool.get(int(index), rng)
                        pairs.extend(object_pairs(int(index), self.images[int(index)], view, rng, self.conf["view"]))
                    if not pairs:
                        continue
                    self.model(self._pack(pairs)[0])
        finally:
            for m, momentum in zip(norms, momenta):
                m.momentum = momentum
            if was_training:
                self._train_mode()
            else:
                self.model.eval()

    def score(self, model: AirCode) -> dict[str, Any]:
        """Validation figures of ``model`` as it is (no BatchNorm recalibration, nothing kept)."""
        batch_objects = int({**validation_conf, **self.conf["validation"]}["batch_objects"])
        return score_validation(model, self.val_pairs, self.val_box_pairs, self.val_frame_pairs, self.val_bent_pairs,
                                self.val_bent_box_pairs, self.val_neighbour_box_pairs, batch_objects)

    def validate(self) -> dict[str, Any] | None:
        """Revisit AP etc. on the validation pairs; keeps checkpoint_best.pt on a new best AP."""
        if not self.val_pairs:
            return None
        started = time.perf_counter()
        self.recalibrate_batchnorm()
        metrics = {"step": self.step, **self.score(self.model), "seconds": time.perf_counter() - started}
        if self.baseline is None:
            self.baseline = mean_descriptor_baseline(self.val_pairs)
        self.validations.append(metrics)
        self._append_log({"type": "validation", **metrics})
        self.plot_curves()
        if self.best is None or metrics["selection"] > self.best.get("selection", float("-inf")):
            self.best = dict(metrics)
            self.best_state = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
            # Step 0 too: a fine-tune's start can stay its best, and a resumed run must still export it.
            if self.out_dir is not None:
                self.save_checkpoint(self.out_dir / "checkpoint_best.pt")
        start = self.conf["average_from"]
        if start is not None and self.step > 0 and self.step >= int(start):
            self.fold_into_average()
        return metrics

    def fold_into_average(self) -> None:
        """Add the current weights (and BatchNorm statistics) to the equal-weight running
        average; integer buffers (BatchNorm's batch counter) keep the latest value."""
        current = self.model.state_dict()
        if self.average is None:
            self.average = {"state": {k: v.detach().clone().float() if v.is_floating_point() else v.clone() for k, v in current.items()}, "steps": [self.step]}
            return
        if self.average["steps"][-1] == self.step:
            return  # validate() called again at the same step must not count these weights twice
        count = len(self.average["steps"])
        state = self.average["state"]
        for name, value in current.items():
            if value.is_floating_point():
                state[name] += (value.detach().float() - state[name]) / (count + 1)
            else:
                state[name] = value.clone()
        self.average["steps"].append(self.step)

    # ------------------------------------------------------------------ checkpoints
    def _append_log(self, record: dict[str, Any]) -> None:
        if self.out_dir is None:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        with (self.out_dir / "history.jsonl").open("a") as handle:
            handle.write(json.dumps(_jsonable(record)) + "\n")

    def plot_curves(self) -> None:
        """``training_curves.png`` in the run folder from its history (curves.plot_training_curves). A
        picture is never worth a run: a failure to draw it is logged, not raised."""
        if self.out_dir is None or not (self.out_dir / "history.jsonl").is_file():
            return
        from .curves import plot_training_curves

        try:
            plot_training_curves(self.out_dir / "history.jsonl", self.out_dir / "training_curves.png")
        except Exception as exc:  # noqa: BLE001 - matplotlib can fail in many ways; training goes on
            logger.warning("could not draw %s: %s", self.out_dir / "training_curves.png", exc)

    def state(self) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "model": self.model.state_dict(),
            "model_conf": dict(self.model.conf),
            "optimizer": self.optimizer.state_dict(),
            "step": self.step,
            "epoch": self.epoch,
            "order": list(self._order),
            "cursor": self._cursor,
            "rng": self.rng.bit_generator.state,
            "sequence_rng": self.sequence_rng.bit_generator.state,
            "class_rng": self.class_rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "pool_generations": self.pool.generations(),
            "history": self.history,
            "validations": self.validations,
            "best": self.best,
            "baseline": self.baseline,
            "step_seconds": self.step_seconds,
            "keypoints": self.keypoints,
            "keypoint_conf": self.keypoint_conf,
            "image_keys": [image.record.key for image in self.images],
            "validation_set": self.validation_signature(),
            "initialized_from": self.initialized_from,
            "average": self.average,
        }

    @property
    def keypoint_conf(self) -> dict[str, Any]:
        """The extractor's conf, which the checkpoint and the card record ({} when it has none)."""
        return dict(getattr(self.extractor, "conf", {}))

    def validation_signature(self) -> list:
        """What makes two runs' validation figures comparable: the same objects and key-point sets."""
        return [
            [p.image_index, p.object_index, len(p.positions_a), len(p.positions_b)]
            for p in [*self.val_pairs, *self.val_box_pairs, *self.val_frame_pairs, *self.val_bent_pairs, *self.val_bent_box_pairs,
                      *self.val_neighbour_box_pairs]
        ]

    def save_checkpoint(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(self.state(), tmp)
        tmp.replace(path)
        return path

    def _require_model_conf(self, path: str | Path, conf: dict[str, Any], *, tensorless_may_differ: bool = False) -> None:
        """Weights of another architecture cannot load into this run's model: say which differs.
        ``tensorless_may_differ``: the keys without tensors (TENSORLESS_CONF: the pooling and
        output powers) may differ, as when fine-tuning a file under another power."""
        ours = dict(self.model.conf)
        if tensorless_may_differ:
            conf = {k: v for k, v in conf.items() if k not in TENSORLESS_CONF}
            ours = {k: v for k, v in ours.items() if k not in TENSORLESS_CONF}
        if conf != ours:
            raise ValueError(f"{path} has model conf {conf}, this run builds {ours}")

    def load_initial_weights(self, path: str | Path, loaded: tuple[AirCode, Any] | None = None) -> None:
        """Start from a weights file (save_weights: e.g. the shipped default) instead of a
        random initialisation: fine-tuning. The optimizer and the step count start afresh;
        the model card names the file in ``initialized_from`` (with its card's ``exported`` and
        ``training_stages``, when it has them). The run's own pooling and output powers apply
        (train_main takes the file's unless ``--model-conf`` sets them). ``loaded``: what
        ``load_weights(path)`` returned, when the caller has already read the file."""
        model, info = loaded if loaded is not None else load_weights(path, keypoints=self.keypoints)
        # A whole-frame whitening (aircode-db whiten-frames) was fitted on the start's descriptors,
        # which the fine-tune changes: it is left out, to be refitted on the result.
        conf = {k: v for k, v in dict(model.conf).items() if k != "frame_whitening_rank"}
        self._require_model_conf(path, conf, tensorless_may_differ=True)
        if model.frame_whitening_rank:
            logger.info("%s whitens its whole frames on their own; the fine-tune starts without that "
                        "(refit it on the result with aircode-db whiten-frames)", path)
        state = {k: v for k, v in model.state_dict().items() if not k.startswith("frame_")}
        self.model.load_state_dict(state)  # float16 files load into the float32 model
        self._train_mode()
        self.initialized_from = {"path": str(path), "weights_id": info.id, "trained": bool(info.trained)}
        card = info.model_card or {}
        # The start's own lineage travels with the fine-tune's card: how it was made, its stages.
        self.initialized_from.update({k: card[k] for k in ("exported", "training_stages") if card.get(k)})

    def load_checkpoint(self, path: str | Path) -> None:
        state = torch.load(Path(path), map_location="cpu", weights_only=False)
        if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{path} is not an aircode-db training checkpoint")
        if state["keypoints"] != self.keypoints:
            raise ValueError(f"{path} was trained with key-points {state['keypoints']!r}, this run uses {self.keypoints!r}")
        ours = self.keypoint_conf
        if "keypoint_conf" in state and state["keypoint_conf"] != ours:
            # Cached views and the optimizer's moments belong to the key-points the run began with.
            raise ValueError(f"{path} was trained with key-point conf {state['keypoint_conf']}, this run "
                             f"detects with {ours} (resume with the same --keypoint-conf)")
        self._require_model_conf(path, state["model_conf"])
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step = int(state["step"])
        self.epoch = int(state["epoch"])
        self.history = list(state["history"])
        self.validations = list(state["validations"])
        self.best = state["best"]
        # A saved best this run cannot compare with is dropped: it keeps the best from here on.
        saved_set = state.get("validation_set")
        incomparable = None
        if self.best is not None and "selection" not in self.best:
            incomparable = "has no selection score (a checkpoint from before box validation)"
        elif self.best is not None and saved_set is not None and saved_set != self.validation_signature():
            incomparable = "was measured on another validation set"
        if incomparable is not None:
            logger.info("checkpoint's best validation %s; keeping the best from here on", incomparable)
            self.best = None
        self.baseline = state["baseline"]
        self.initialized_from = state.get("initialized_from")
        self.average = state.get("average")
        self.step_seconds = list(state["step_seconds"])
        torch.set_rng_state(state["torch_rng"])
        if state["image_keys"] == [image.record.key for image in self.images]:
            # Same data: continue the batch order and the warp generations exactly.
            self._order = list(state["order"])
            self._cursor = int(state["cursor"])
            self.rng.bit_generator.state = state["rng"]
            if "sequence_rng" in state:
                self.sequence_rng.bit_generator.state = state["sequence_rng"]
            if "class_rng" in state:
                self.class_rng.bit_generator.state = state["class_rng"]
            self.pool.restore(state["pool_generations"])
        best_path = Path(path).with_name("checkpoint_best.pt")
        if self.best is not None and best_path.is_file():
            self.best_state = torch.load(best_path, map_location="cpu", weights_only=False)["model"]

    # ------------------------------------------------------------------ run
    def fit(self, *, progress: bool = True) -> dict[str, Any]:
        """Train up to conf['steps'] (or the time budget); returns a summary."""
        from tqdm import tqdm

        started = time.perf_counter()
        budget = float(self.conf["max_minutes"]) * 60.0 if self.conf["max_minutes"] else None
        if self.conf["warp_worker"]:
            self.pool.start(order_seed=int(self.conf["seed"]))
        stopped_by = "steps"
        try:
            if self.val_pairs and not self.validations:
                self.validate()  # step 0 = the random initialisation
            total = int(self.conf["steps"])
            bar = tqdm(total=total, initial=self.step, disable=not progress, dynamic_ncols=True, desc="train")
            val_every = int(self.conf["val_every"])
            checkpoint_every = int(self.conf["checkpoint_every"])
            while self.step < total:
                if budget is not None:
                    elapsed = time.perf_counter() - started
                    recent = self.step_seconds[-10:]
                    step_estimate = float(np.mean(recent)) if recent else 0.0
                    val_estimate = self.validations[-1]["seconds"] if self.validations else 0.0
                    if elapsed + step_estimate + val_estimate + 5.0 > budget:
                        stopped_by = "time"
                        break
                record = self.train_step()
                bar.update(1)
                bar.set_postfix(
                    loss=f"{record['total']:.3f}",
                    pos=f"{record['positive']:.3f}",
                    neg=f"{record['negative']:.3f}",
                    sp=f"{record['sparse']:.4f}",
                    dn=f"{record['dense']:.4f}",
                    s_pos=f"{record['positive_score']:.2f}",
                    s_neg=f"{record['hardest_negative_score']:.2f}",
                    obj=record["objects"],
                    s=f"{record['seconds']:.1f}",
                )
                if val_every > 0 and self.step % val_every == 0 and self.step < total:
                    metrics = self.validate()
                    if metrics is not None:
                        box = f" box AP {metrics['box_ap']:.4f}" if "box_ap" in metrics else ""
                        bar.write(
                            f"step {self.step}: val AP {metrics['ap']:.4f}{box} S+ {metrics['positive_mean']:.3f} "
                            f"S- {metrics['negative_mean']:.3f} R@1 {metrics['recall_at_1']:.3f}"
                        )
                if self.out_dir is not None and checkpoint_every > 0 and self.step % checkpoint_every == 0:
                    self.save_checkpoint(self.out_dir / "checkpoint_last.pt")
            bar.close()
            if self.val_pairs and (not self.validations or self.validations[-1]["step"] != self.step):
                self.validate()
            if self.out_dir is not None:
                self.save_checkpoint(self.out_dir / "checkpoint_last.pt")
            self.plot_curves()
        finally:
            self.pool.stop()
        return self.summary(stopped_by=stopped_by, seconds=time.perf_counter() - started)

    def summary(self, *, stopped_by: str = "steps", seconds: float | None = None) -> dict[str, Any]:
        recent = self.history[-20:]
        keys = ("total", "positive", "negative", "sparse", "dense", "positive_score", "negative_score", "hardest_negative_score")
        first = self.history[:20]
        steady = self.step_seconds[5:] or self.step_seconds
        return {
            "steps": self.step,
            "epochs": self.epoch,
            "stopped_by": stopped_by,
            "run_seconds": seconds,
            "setup_seconds": self.setup_seconds,
            "step_seconds_mean": float(np.mean(steady)) if steady else None,
            "objects_per_step_mean": float(np.mean([h["objects"] for h in self.history])) if self.history else None,
            "losses_first_20": {k: float(np.mean([h[k] for h in first])) for k in keys} if first else None,
            "losses_last_20": {k: float(np.mean([h[k] for h in recent])) for k in keys} if recent else None,
            "validation_initial": self.validations[0] if self.validations else None,
            "validation_final": self.validations[-1] if self.validations else None,
            "validation_best": self.best,
            "validation_baseline_mean_descriptor": self.baseline,
            "warp_pool": {"computed": self.pool.computed, "loaded_from_cache": self.pool.loaded},
        }

    def _model_with(self, state: dict[str, torch.Tensor]) -> AirCode:
        """A fresh model of this run's conf holding ``state`` (the training model is left as is)."""
        model = AirCode(dict(self.model.conf))
        model.load_state_dict(state)
        return model

    def export(
        self, path: str | Path, *, summary: dict[str, Any], use_best: bool = True, try_mean: bool = False
    ) -> tuple[str, Path]:
        """save_weights + ``<path>.json`` model card; exports the best-validation weights when known.

        Candidates beside the best checkpoint, each scored on validation and exported when its
        selection is higher (the card keeps each one's figures either way):
        try_mean: the element-wise mean of the best and the last weights (BatchNorm statistics
        averaged too), ``mean_candidate``; a weight average kept by conf ``average_from`` of at
        least two validated steps, ``average_candidate``.
        """
        path = Path(path)
        exported = "last"
        if not (self.validations and self.validations[-1]["step"] == self.step):
            self.recalibrate_batchnorm()  # validation already did it for these weights
        model = self.model
        has_best = self.best is not None and getattr(self, "best_state", None) is not None
        if use_best and has_best:
            model = self._model_with(self.best_state)
            exported = f"best validation AP (step {self.best['step']})"
        candidates: list[tuple[str, str, str, dict[str, torch.Tensor]]] = []  # (card key, label, exported as, state)
        if try_mean and has_best and self.best["step"] != self.step:
            last = self.model.state_dict()
            mean = {k: (v.float() + last[k].float()).div(2).to(v.dtype) if v.is_floating_point() else last[k] for k, v in self.best_state.items()}
            steps = f"steps {self.best['step']} and {self.step}"
            candidates.append(("mean_candidate", f"mean of {steps}", f"mean of the best-validation and the last weights ({steps})", mean))
        if self.average is not None and len(self.average["steps"]) >= 2:
            steps = self.average["steps"]
            label = f"average of the {len(steps)} validated steps {steps[0]}-{steps[-1]}"
            what = f"equal-weight average of the weights of the {len(steps)} validations at steps {', '.join(map(str, steps))}"
            candidates.append(("average_candidate", label, what, self.average["state"]))
        extra: dict[str, Any] = {}
        if self.best is not None and not (use_best and has_best):
            # The last weights ship (--export-last, or a run resumed without checkpoint_best.pt), so
            # the card's figures and threshold must be theirs, not the best checkpoint's.
            last = self.validations[-1] if self.validations and self.validations[-1]["step"] == self.step else None
            if last is None and self.val_pairs:
                last = {"step": self.step, **self.score(self.model)}
            if last is not None:
                if use_best:
                    exported = f"last (step {self.step}; the best checkpoint, step {self.best['step']}, was not on disk)"
                extra["validation_best_checkpoint"] = self.best
                extra["validation_best"] = last
                extra["threshold"], extra["box_threshold"] = last["threshold"], last.get("box_threshold")
        chosen = self.best if has_best else None
        for key, label, what, state in candidates if self.val_pairs and has_best else []:
            candidate = self._model_with(state)
            figures = {"step": label, **self.score(candidate.eval())}
            extra[key] = figures
            logger.info("%s: validation selection %.4f (best so far %.4f)", label, figures["selection"], chosen["selection"])
            if figures["selection"] > chosen["selection"]:
                model, exported, chosen = candidate, what, figures
        if chosen is not None and chosen is not self.best:
            extra["validation_best_checkpoint"] = self.best
            extra["validation_best"] = chosen
            extra["threshold"], extra["box_threshold"] = chosen["threshold"], chosen.get("box_threshold")
        model.eval()
        card = {**self.model_card(summary, exported=exported), **_jsonable(extra)}
        if self.val_pairs:
            record_object_scales(card, model, self.val_records, self.extractor, self.conf["object_scales"],
                                 val_data=self.data_specs.get("val", []), keypoint_conf=self.conf["object_keypoint_conf"],
                                 cache_dir=self.cache_dir, view_conf=self.conf["view"])
        # A fine-tune of trained weights exports trained weights whatever it picks; from a random
        # start, only weights past step 0 are trained.
        start_trained = bool((self.initialized_from or {}).get("trained", False))
        trained = start_trained or (self.step > 0 and not (exported.startswith("best") and self.best["step"] == 0))
        weights_id = save_weights(path, model, keypoints=self.keypoints, model_card=card, trained=trained)
        card = {"weights_id": weights_id, **card}
        card_path = path.with_suffix(".json")
        card_path.write_text(json.dumps(_jsonable(card), indent=2) + "\n")
        return weights_id, card_path

    def model_card(self, summary: dict[str, Any], *, exported: str) -> dict[str, Any]:
        return _jsonable(
            {
                "model": MODEL_DESCRIPTION,
                "keypoints": self.keypoints,
                "keypoint_conf": self.keypoint_conf,
                "model_conf": dict(self.model.conf),
                "exported": exported,
                "data": self.data_specs.get("train", []),
                "val_data": self.data_specs.get("val", []),
                "num_train_images": self.num_train_images,
                "num_train_images_mirrored": self.num_train_images_mirrored,  # of num_train_images (--mirror-images)
                "num_train_images_with_objects": len(self.images),
                # absent = warped views only, so earlier cards keep their bytes
                **({"sequence_pairs": [{"path": p.folder, "stride": p.stride, "frames": len(p.frames), "pairs": len(p.pairs)}
                                       for p in self.sequences],
                    "sequence_gaps": list(self.conf["sequence_gaps"]),
                    "sequence_probability": self.conf["sequence_probability"]} if self.sequences else {}),
                "num_val_images": self.num_val_images,
                "num_val_objects": len(self.val_pairs),
                "num_val_frames": len(self.val_frame_pairs),
                "num_val_bent": len(self.val_bent_pairs),
                "num_val_neighbours": len(self.val_neighbour_box_pairs),
                "initialized_from": self.initialized_from,  # None = a random initialisation
                "seed": self.conf["seed"],
                "batch_images": self.conf["batch_images"],
                "lr": self.conf["lr"],
                "lr_schedule": self.conf["lr_schedule"],
                "lr_min": self.conf["lr_min"],
                "lr_warmup": self.conf["lr_warmup"],
                "average_from": self.conf["average_from"],
                "negative_memory": self.conf["negative_memory"],
                # absent = random batches only, so earlier cards keep their bytes
                **({"class_batches": {"probability": float(self.conf["class_batches"]),
                                      "min_images": int(self.conf["class_batch_min_images"]),
                                      "categories": len(self.class_images)}}
                   if self.conf["class_batches"] else {}),
                # absent = one set per whole frame, so earlier cards keep their bytes
                **({"frame_pooling": describe_frame_pooling(FRAME_POOLING_GRIDS)} if self.conf["frame_pooling"] else {}),
                # absent = every module trained, so earlier cards keep their bytes
                **({"frozen": list(self.conf["frozen"])} if self.conf["frozen"] else {}),
                **({"freeze_batchnorm": True} if self.conf["freeze_batchnorm"] else {}),
                "precision": "bf16 autocast" if self.autocast else "fp32",
                "weight_decay": self.conf["weight_decay"],
                "optimizer": "RMSprop",
                "grad_clip": self.conf["grad_clip"],
                "loss": self.loss_conf,
                "view": self.conf["view"],
                # absent = no bends (homography views only), so earlier cards keep their bytes
                **({"deformation": self.pool.deformation_conf} if self.pool.deformation_conf else {}),
                # absent = augment.homography_conf as built in, so earlier cards keep their bytes
                **({"homography": self.conf["homography"]} if self.conf["homography"] else {}),
                "views_per_image": self.conf["views_per_image"],
                # Operating point for revisit matching, read by evaluation/ and the server docs.
                "threshold": (self.best or {}).get("threshold"),
                "box_threshold": (self.best or {}).get("box_threshold"),
                "validation_protocol": validation_protocol(),
                "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "host": {"python": platform.python_version(), "torch": str(torch.__version__), "threads": torch.get_num_threads()},
                **summary,
            }
        )


class ClassBatchError(ValueError):
    """conf class_batches is on and no category has enough training images to draw a batch from."""


class CameraPathError(ValueError):
    """A camera path of ``sequence_pairs`` that gives no training pair."""


@dataclass
class CameraPath:
    """One real camera path of ``sequence_pairs``: each kept frame cut once as a whole frame
    (positions, descriptors; None for a frame with too few key-points) and the index pairs of
    frames that train together."""

    folder: str
    stride: int
    frames: list[tuple[np.ndarray, np.ndarray] | None]
    pairs: list[tuple[int, int]]


def load_camera_paths(specs: list, features: FeatureCache, view: dict[str, Any],
                      gaps: list[int]) -> list[CameraPath]:
    """Every kept frame of each ``[folder, stride]`` cut as a whole frame (views.whole_frame_cut, its
    key-points cached as training images' are), and its pairs: frames ``gaps[0]`` to ``gaps[1]``
    kept frames apart, both with at least ``min_keypoints`` (a frame with fewer drops out of its
    pairs). Raises CameraPathError naming a path that gives no pair."""
    # The eval's image suffixes (PGM included), so a path reads here as its sequence bench reads it.
    from ..evaluation.datasets import list_images

    min_keypoints = int({**view_conf, **view}["min_keypoints"])  # whole_frame_cut's, for the message
    low, high = (int(v) for v in gaps)
    paths = []
    for folder, stride in specs:
        frames = []
        for image in list_images(Path(folder))[:: int(stride)]:
            with Image.open(image) as im:
                width, height = im.size
            frames.append(whole_frame_cut(features(ImageRecord(path=Path(image), width=width, height=height)), height,
                                          width, view))
        usable = [i for i, cut in enumerate(frames) if cut is not None]
        pairs = gap_pairs(usable, (low, high))
        if not pairs:
            raise CameraPathError(f"camera path {folder} gives no pair: {len(frames)} frames at stride {stride}, "
                                  f"{len(usable)} with {min_keypoints}+ key-points, gaps {low}-{high}")
        paths.append(CameraPath(str(folder), int(stride), frames, pairs))
        logger.info("camera path %s: %d frames at stride %d, %d pairs %d-%d frames apart", folder, len(frames),
                    stride, len(pairs), low, high)
    return paths


# ---------------------------------------------------------------------- CLI


def pool_descriptor_rows(descriptor: torch.Tensor, groups: list[int] | None) -> torch.Tensor:
    """(M, D) unit descriptors of consecutive groups of ``groups[i]`` rows -> (len(groups), D):
    each group's L2-normalised sum (encoder.regions.pool_descriptors, differentiable). None =
    every row is its own group (returned as it is)."""
    if groups is None:
        return descriptor
    if sum(groups) != descriptor.shape[0] or min(groups, default=1) < 1:
        raise ValueError(f"groups {groups} do not partition {descriptor.shape[0]} rows")
    index = torch.repeat_interleave(torch.arange(len(groups), device=descriptor.device),
                                    torch.tensor(groups, device=descriptor.device))
    total = descriptor.new_zeros(len(groups), descriptor.shape[1]).index_add(0, index, descriptor)
    return torch.nn.functional.normalize(total, p=2, dim=-1)


def category_images(images: list[ImageObjects], min_images: int) -> dict[int, list[int]]:
    """{category id: the indices of ``images`` holding a usable object of it}, only the categories
    with at least ``min_images`` distinct source images (an image and its mirror count once)."""
    members: dict[int, list[int]] = {}
    for index, image in enumerate(images):
        for category in sorted({image.record.objects[i].category_id for i in image.object_indices}):
            members.setdefault(category, []).append(index)
    return {
        category: indices for category, indices in members.items()
        if len({images[i].record.path for i in indices}) >= min_images
    }


def not_negatives(pairs: list[ObjectPair]) -> torch.Tensor | None:
    """(n, n) bool: True where one pair is a whole frame and the other an object of the same
    image (the frame contains it, so pushing them apart would teach the wrong thing); None
    when the batch has no whole frame."""
    frames = torch.tensor([p.whole_frame for p in pairs], dtype=torch.bool)
    if not bool(frames.any()):
        return None
    image = torch.tensor([p.image_index for p in pairs])
    same_image = image[:, None] == image[None, :]
    return same_image & (frames[:, None] | frames[None, :])


def parse_sequence_pairs(text: str) -> tuple[Path, int]:
    """``DIR`` or ``DIR:STRIDE`` (a camera path, every STRIDE-th frame) -> (folder, stride)."""
    folder, sep, stride = text.rpartition(":")
    if not sep or not stride.isdigit():
        return Path(text), 1
    if int(stride) < 1:
        raise argparse.ArgumentTypeError(f"stride must be >= 1 in {text!r}")
    return Path(folder), int(stride)


def gap_pairs(indices: list[int], gaps: tuple[int, int]) -> list[tuple[int, int]]:
    """The pairs (i, j) of a camera path's frame ``indices`` whose index gap j - i lies in ``gaps``
    (LOW, HIGH), in order: the real pairs of train's and whiten-frames' --sequence-pairs."""
    low, high = gaps
    return [(i, j) for i in indices for j in indices if low <= j - i <= high]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="aircode-db train",
        description="Train AirCode on instance-segmentation images (COCO JSON or YOLO-seg).",
    )
    parser.add_argument("--data", action="append", required=True, metavar="PATH[::SPLIT]",
                        help="training set (repeatable): COCO root / JSON or YOLO-seg label folder; default split 'train'")
    parser.add_argument("--val-data", action="append", default=[], metavar="PATH[::SPLIT]",
                        help="validation set (repeatable); default split 'val'")
    parser.add_argument("--keypoints", default="sift", choices=["sift", "superpoint"])
    parser.add_argument("--superpoint-weights", default=None, help="superpoint_v1.pth-layout state dict (for --keypoints superpoint)")
    parser.add_argument("--keypoint-conf", type=parse_keypoint_conf, default={}, metavar="JSON",
                        help="the training and validation views' key-point conf overrides, e.g. the served "
                        "objects' '{\"contrast_threshold\": 0.02, \"max_keypoints\": -1}' for SIFT; recorded on "
                        "the card as keypoint_conf (default {}: the extractor's own)")
    parser.add_argument("--steps", type=int, default=train_conf["steps"])
    parser.add_argument("--batch-images", type=int, default=train_conf["batch_images"])
    parser.add_argument("--lr", type=float, default=train_conf["lr"])
    parser.add_argument("--lr-schedule", default=train_conf["lr_schedule"], choices=["constant", "cosine"],
                        help="cosine decays lr to --lr-min over --steps (by global step, so --resume keeps the curve)")
    parser.add_argument("--lr-min", type=float, default=train_conf["lr_min"])
    parser.add_argument("--lr-cycle-start", type=int, default=train_conf["lr_cycle_start"], metavar="STEP",
                        help="cosine: start the curve at --lr from this global step (a warm restart when resuming)")
    parser.add_argument("--lr-warmup", type=int, default=train_conf["lr_warmup"], metavar="STEPS",
                        help="raise lr linearly over this many steps from --lr-cycle-start (use with --init-weights)")
    parser.add_argument("--precision", default=train_conf["precision"], choices=["fp32", "bf16", "auto"],
                        help="bf16 autocasts the matmuls (about 2x faster on CPUs with AMX/AVX512-BF16); auto = bf16 where native")
    parser.add_argument("--weight-decay", type=float, default=train_conf["weight_decay"])
    parser.add_argument("--grad-clip", type=float, default=train_conf["grad_clip"])
    parser.add_argument("--seed", type=int, default=train_conf["seed"])
    parser.add_argument("--out", default=None, help="run folder for checkpoints and history (e.g. runs/NAME)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint_last.pt")
    parser.add_argument("--init-weights", default=None, metavar="PATH",
                        help="fine-tune: start from this weights file (e.g. the shipped default) instead of a random init")
    parser.add_argument("--export", default=None, help="write the final weights (+ .json model card) here")
    parser.add_argument("--export-last", action="store_true", help="export the last weights instead of the best-validation ones")
    parser.add_argument("--export-mean", action="store_true",
                        help="also score the mean of the best and the last weights on validation; export it when it scores higher")
    parser.add_argument("--average-from", type=int, default=None, metavar="STEP",
                        help="from this step on, average the weights of every validation (stochastic weight averaging); "
                        "--export ships the average when validation prefers it")
    parser.add_argument("--negative-memory", type=int, default=train_conf["negative_memory"], metavar="STEPS",
                        help="also search the hardest negative among the descriptors of this many earlier steps (cross-batch memory)")
    parser.add_argument("--class-batches", type=float, default=train_conf["class_batches"], metavar="P",
                        help="hard negatives by category: with probability P a step's images all hold an object of one "
                        "category (uniform over categories with >= 4 images), else a random batch; 0 = off")
    parser.add_argument("--frame-pooling", action="store_true",
                        help="train whole frames as served: a whole-frame pair's descriptor is the normalised sum over "
                        "the frame and its pooling boxes (encoder.regions.FRAME_POOLING_GRIDS); needs whole frames")
    parser.add_argument("--freeze", action="append", default=[], metavar="MODULE",
                        help="keep this AirCode module's weights fixed (repeatable), e.g. 'output' to fine-tune a "
                        "whitened file through its whitening; modules: position_encoder, layers, graph_out, "
                        "location_1, location_2, content_1, content_2, output")
    parser.add_argument("--freeze-batchnorm", action="store_true",
                        help="keep every BatchNorm's running statistics as loaded (no update in training, no "
                        "recalibration before validation): fine-tune a file whose statistics are part of its calibration")
    parser.add_argument("--val-every", type=int, default=train_conf["val_every"])
    parser.add_argument("--val-max-images", type=int, default=None)
    add_object_scales_arg(parser, "the exported")
    parser.add_argument("--checkpoint-every", type=int, default=train_conf["checkpoint_every"])
    parser.add_argument("--cache-dir", default=None, help="key-point cache (default OUT/../.cache/keypoints or none)")
    add_mirror_arg(parser, "train")
    parser.add_argument("--max-minutes", type=float, default=None, help="wall-clock budget from start-up; stops cleanly (validate, save, export) within it")
    parser.add_argument("--threads", type=int, default=None, help="torch / OpenCV CPU threads (the warp-view worker is one more thread)")
    parser.add_argument("--views-per-image", type=int, default=train_conf["views_per_image"])
    parser.add_argument("--refresh-per-step", type=int, default=train_conf["refresh_per_step"])
    parser.add_argument("--no-warp-worker", action="store_true", help="refresh warped views in the main thread (reproducible)")
    parser.add_argument("--max-keypoints-per-object", type=int, default=None)
    parser.add_argument("--max-objects-per-image", type=int, default=None)
    parser.add_argument("--box-probability", type=float, default=None,
                        help="chance an object is given by its box instead of its mask (default 0.3)")
    parser.add_argument("--box-context-shift", type=float, default=None, metavar="P",
                        help="chance a box-given object's warped view gets the background of a displaced box, as when a "
                        "tracked object moves across the scene (default 0)")
    parser.add_argument("--box-context-shift-range", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
                        help="that displacement as a fraction of the box's size (default 0.25 1)")
    parser.add_argument("--random-regions-per-image", type=int, default=None, metavar="N",
                        help="also train on N random boxes per image as extra objects (default 0)")
    parser.add_argument("--random-region-width", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
                        help="random box width as a fraction of the image width (default 0.1 0.45)")
    parser.add_argument("--neighbour-regions-per-image", type=int, default=None, metavar="N",
                        help="also train on up to N boxes per image beside an object's box (moved by "
                        "--neighbour-region-shift of its size), each that object's negative (default 0)")
    parser.add_argument("--neighbour-region-shift", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
                        help="a neighbour box is moved by LOW-HIGH of its width and height (default 0.3 0.7)")
    parser.add_argument("--whole-frame-probability", type=float, default=None, metavar="P",
                        help="chance an image also trains as one whole-frame object, the region relocalization sends (default 0)")
    parser.add_argument("--whole-frame-crop", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
                        help="the whole frame's warped view is a random crop of LOW-HIGH of its width and height (default 1 1)")
    parser.add_argument("--whole-frame-crop-both", action="store_true", default=None,
                        help="crop the original view of a whole frame too; the warped crop overlaps it (needs --whole-frame-crop)")
    add_subsample_args(parser, "an object pair")
    parser.add_argument("--occlusion-probability", type=float, default=None, metavar="P",
                        help="chance a pair given by a box has an occluder in front of part of its warped view: a "
                        "rectangle of --occlusion-size of the box takes the key-points of another part of the view (default 0)")
    parser.add_argument("--occlusion-size", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
                        help="the occluder's width and height as fractions of the box's, each drawn in LOW-HIGH (default 0.25 0.6)")
    add_deformation_args(parser, "a warped view")
    parser.add_argument("--whole-frame-unbent", action="store_true", default=None,
                        help="a bent view trains no whole-frame pair: frames train on unbent views only (needs --deform-probability)")
    parser.add_argument("--whole-frame-max-keypoints", type=int, default=None, metavar="N",
                        help="strongest key-points kept per whole frame (default: --max-keypoints-per-object; the service cuts frames at 512)")
    for name in ("positive", "negative", "sparse", "dense"):
        parser.add_argument(f"--{name}-weight", type=float, default=None, help=f"loss weight (default {loss_defaults[name + '_weight']})")
    for name in ("positive", "negative"):
        parser.add_argument(f"--{name}-margin", type=float, default=None, metavar="S",
                            help=f"cosine margin of the {name} term (default {loss_defaults[name + '_margin']}; a whitened "
                            "file's similarities sit lower: see docs/TRAINING.md stage 19)")
    parser.add_argument("--negative-temperature", type=float, default=None, metavar="TAU",
                        help="the negative term over all negatives, each one's hinge weighted by softmax(S / TAU), so the "
                        "near-hardest ones train too (default 0: the paper's single hardest negative)")
    parser.add_argument("--sequence-pairs", type=parse_sequence_pairs, action="append", default=[], metavar="DIR[:STRIDE]",
                        help="real whole-frame pairs too: frames of this camera path (a folder of frames in name order, "
                        "every STRIDE-th) --sequence-gaps apart; repeatable (never a validation or evaluation sequence)")
    parser.add_argument("--sequence-gaps", type=int, nargs=2, default=train_conf["sequence_gaps"], metavar=("LOW", "HIGH"),
                        help="kept frames LOW to HIGH apart are a real pair")
    parser.add_argument("--sequence-probability", type=float, default=train_conf["sequence_probability"], metavar="P",
                        help="each step, each camera path gives one pair with probability P")
    parser.add_argument("--max-tilt", type=float, default=None, metavar="T",
                        help="foreshorten each warped view too: compressed by a tilt drawn log-uniformly from [1, T] "
                        "along a random direction, as a plane seen obliquely (ASIFT's tilt; default: none)")
    parser.add_argument("--model-conf", default=None, help="JSON AirCode conf overrides, e.g. '{\"head_dim\": 64}'")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def conf_from_args(args: argparse.Namespace) -> dict[str, Any]:
    loss = {f"{n}_weight": getattr(args, f"{n}_weight") for n in ("positive", "negative", "sparse", "dense")}
    loss.update({f"{n}_margin": getattr(args, f"{n}_margin") for n in ("positive", "negative")})
    loss["negative_temperature"] = args.negative_temperature
    view = {
        "max_keypoints_per_object": args.max_keypoints_per_object,
        "max_objects_per_image": args.max_objects_per_image,
        "box_probability": 0.3 if args.box_probability is None else args.box_probability,
        "box_context_shift": args.box_context_shift,
        "box_context_shift_range": list(args.box_context_shift_range) if args.box_context_shift_range else None,
        "random_regions_per_image": args.random_regions_per_image,
        "random_region_width": list(args.random_region_width) if args.random_region_width else None,
        "neighbour_regions_per_image": args.neighbour_regions_per_image,
        "neighbour_region_shift": list(args.neighbour_region_shift) if args.neighbour_region_shift else None,
        "whole_frame_probability": args.whole_frame_probability,
        "whole_frame_crop": list(args.whole_frame_crop) if args.whole_frame_crop else None,
        "whole_frame_max_keypoints": args.whole_frame_max_keypoints,
        "whole_frame_crop_both": args.whole_frame_crop_both,
        "whole_frame_unbent": args.whole_frame_unbent,
        "subsample_probability": args.subsample_probability,
        "subsample_keypoints": list(args.subsample_keypoints) if args.subsample_keypoints else None,
        "occlusion_probability": args.occlusion_probability,
        "occlusion_size": list(args.occlusion_size) if args.occlusion_size else None,
    }
    return {
        "steps": args.steps,
        "batch_images": args.batch_images,
        "lr": args.lr,
        "lr_schedule": args.lr_schedule,
        "lr_min": args.lr_min,
        "lr_cycle_start": args.lr_cycle_start,
        "lr_warmup": args.lr_warmup,
        "precision": args.precision,
        "weight_decay": args.weight_decay,
        "grad_clip": args.grad_clip,
        "seed": args.seed,
        "views_per_image": args.views_per_image,
        "warp_worker": not args.no_warp_worker,
        "refresh_per_step": args.refresh_per_step,
        "val_every": args.val_every,
        "checkpoint_every": args.checkpoint_every,
        "max_minutes": args.max_minutes,
        "average_from": args.average_from,
        "negative_memory": args.negative_memory,
        "class_batches": args.class_batches,
        "frame_pooling": args.frame_pooling,
        "frozen": list(args.freeze),
        "freeze_batchnorm": args.freeze_batchnorm,
        "model": json.loads(args.model_conf) if args.model_conf else {},
        "loss": {k: v for k, v in loss.items() if v is not None},
        "view": {k: v for k, v in view.items() if v is not None},
        "validation": {"max_images": args.val_max_images} if args.val_max_images else {},
        "object_scales": list(args.object_scales),
        "object_keypoint_conf": args.object_keypoint_conf,
        "deformation": deformation_from_args(args),
        "homography": {"max_tilt": args.max_tilt} if args.max_tilt is not None else None,
        "sequence_pairs": [[str(folder), stride] for folder, stride in args.sequence_pairs],
        "sequence_gaps": list(args.sequence_gaps),
        "sequence_probability": args.sequence_probability,
    }


def _default(value: str, inherited: str | None) -> str:
    return f"(default: {inherited}, else {value})" if inherited else f"(default {value})"


def add_subsample_args(parser: argparse.ArgumentParser, what: str, inherited: str | None = None) -> None:
    """--subsample-probability / --subsample-keypoints (train and whiten; ``inherited`` names
    where an unset option's value comes from before the built-in default)."""
    parser.add_argument("--subsample-probability", type=float, default=None, metavar="P",
                        help=f"chance {what} is cut down to a small object: each view keeps a random subset of "
                        f"its key-points, sized by --subsample-keypoints {_default('0', inherited)}")
    parser.add_argument("--subsample-keypoints", type=int, nargs=2, default=None, metavar=("LOW", "HIGH"),
                        help=f"that subset's size, drawn log-uniformly per view {_default('8 40', inherited)}")


def add_deformation_args(parser: argparse.ArgumentParser, what: str, inherited: str | None = None) -> None:
    """--deform-probability / --deform-grid / --deform-amplitude (train and whiten; ``inherited``
    as for add_subsample_args)."""
    parser.add_argument("--deform-probability", type=float, default=None, metavar="P",
                        help=f"chance {what} is also bent by a smooth random displacement field after the homography, "
                        f"its masks bent alike, as limbs and deforming objects move between frames {_default('0', inherited)}")
    parser.add_argument("--deform-grid", type=int, nargs=2, default=None, metavar=("LOW", "HIGH"),
                        help=f"control cells per side of that field, drawn per view {_default('3 8', inherited)}")
    parser.add_argument("--deform-amplitude", type=float, default=None, metavar="A",
                        help=f"control offsets' std as a fraction of a cell's size {_default('0.07', inherited)}")


def deformation_from_args(args: argparse.Namespace) -> dict[str, Any] | None:
    """The augment.deformation_conf overrides given on the command line; None = none given."""
    given = {
        "probability": args.deform_probability,
        "grid": list(args.deform_grid) if args.deform_grid else None,
        "amplitude": args.deform_amplitude,
    }
    given = {k: v for k, v in given.items() if v is not None}
    return given or None


def check_deformation_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """The --deform-* ranges (augment.check_deformation_conf), as a usage error (exit 2)."""
    try:
        check_deformation_conf(deformation_from_args(args))
    except ValueError as exc:
        parser.error(f"--deform-*: {exc}")


def hold_out_validation(
    records: list[ImageRecord], val_records: list[ImageRecord], max_images: int | None = None
) -> tuple[list[ImageRecord], list[ImageRecord]]:
    """The validation images (the first ``max_images`` of ``val_records``) and the training
    images without them.

    An image is the same image under any folder when its file name is (COCO names are image
    ids; coco_tiny and coco128 share a few), so a validation image never trains, and the
    rest of a split that validation only samples (``coco128::val2017`` past image 40) can.
    """
    if max_images is not None:
        val_records = val_records[: int(max_images)]
    held_out = {r.path.name for r in val_records}
    kept = [r for r in records if r.path.name not in held_out]
    if len(kept) < len(records):
        # Training on a validation image would overstate its AP.
        logger.info("left %d validation images out of training", len(records) - len(kept))
    return kept, val_records


def add_mirror_arg(parser: argparse.ArgumentParser, verb: str) -> None:
    """--mirror-images (train and whiten)."""
    parser.add_argument("--mirror-images", action="store_true",
                        help=f"also {verb} on a left-right mirrored copy of every training image (polygons flipped with it): "
                        "SIFT is not mirror-invariant, so each is a new key-point set of the same objects; the validation "
                        "images are held out before, so neither they nor their mirrors are among them")


def check_subsample_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """--subsample-probability in [0, 1], --subsample-keypoints 5 <= LOW <= HIGH (train and whiten)."""
    if args.subsample_probability is not None and not 0.0 <= args.subsample_probability <= 1.0:
        parser.error(f"--subsample-probability must lie in [0, 1], got {args.subsample_probability}")
    if args.subsample_keypoints is not None and not 5 <= args.subsample_keypoints[0] <= args.subsample_keypoints[1]:
        parser.error(f"--subsample-keypoints needs 5 <= LOW <= HIGH (objects need 5 key-points), got {args.subsample_keypoints}")


def whitened_start_warning(start: WeightsInfo, frozen: list[str]) -> str | None:
    """The warning for a fine-tune that starts from a whitened file and trains its output layer.

    ``aircode-db whiten`` folds the whitening into the output layer; training that layer again
    (docs/TRAINING.md stage 19, and a fine-tune of stage 16's whitened file) collapsed whole-frame AP within
    ~100 steps. Start from the unwhitened input (``whitened_from``) or keep ``output`` frozen.
    None when the start's card names no whitening or ``output`` is frozen."""
    card = start.model_card
    if "output" in frozen or not card.get("whitening"):
        return None
    source = card.get("whitened_from")
    source_id = source.get("weights_id") if isinstance(source, dict) else source
    named = f"its unwhitened input {source_id}" if source_id else "the unwhitened file"
    return (
        f"--init-weights {start.id} is a whitened file; fine-tuning its output layer trains "
        f"through the folded whitening, which has collapsed frame AP before: start from {named} "
        "and whiten afterwards, or pass --freeze output"
    )


def train_main(argv: list[str] | None = None) -> int:
    """Entry point of ``aircode-db train``; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("box_probability", "box_context_shift", "whole_frame_probability", "occlusion_probability", "class_batches"):
        value = getattr(args, name)
        if value is not None and not 0.0 <= value <= 1.0:
            parser.error(f"--{name.replace('_', '-')} must lie in [0, 1], got {value}")
    for name in ("random_region_width", "whole_frame_crop"):
        value = getattr(args, name)
        if value is not None and not 0.0 < value[0] <= value[1] <= 1.0:
            parser.error(f"--{name.replace('_', '-')} needs 0 < LOW <= HIGH <= 1, got {value}")
    if args.neighbour_regions_per_image is not None and args.neighbour_regions_per_image < 0:
        parser.error(f"--neighbour-regions-per-image must be >= 0, got {args.neighbour_regions_per_image}")
    if args.neighbour_region_shift is not None and not 0.0 < args.neighbour_region_shift[0] <= args.neighbour_region_shift[1]:
        parser.error(f"--neighbour-region-shift needs 0 < LOW <= HIGH, got {args.neighbour_region_shift}")
    if args.box_context_shift_range is not None and not 0.0 <= args.box_context_shift_range[0] <= args.box_context_shift_range[1]:
        parser.error(f"--box-context-shift-range needs 0 <= LOW <= HIGH, got {args.box_context_shift_range}")
    check_subsample_args(parser, args)
    if args.occlusion_size is not None and not 0.0 < args.occlusion_size[0] <= args.occlusion_size[1] < 1.0:
        parser.error(f"--occlusion-size needs 0 < LOW <= HIGH < 1, got {args.occlusion_size}")
    check_deformation_args(parser, args)
    if args.whole_frame_crop_both and (args.whole_frame_crop is None or args.whole_frame_crop[0] >= 1.0):
        parser.error("--whole-frame-crop-both crops both views to --whole-frame-crop LOW HIGH; give LOW < 1")
    if args.whole_frame_unbent and not (args.deform_probability or 0.0) > 0.0:
        parser.error("--whole-frame-unbent leaves out the whole frames of bent views; give --deform-probability P > 0")
    if args.whole_frame_max_keypoints is not None and args.whole_frame_max_keypoints < 1:
        parser.error(f"--whole-frame-max-keypoints must be at least 1, got {args.whole_frame_max_keypoints}")
    if args.frame_pooling and not (args.whole_frame_probability or 0.0) > 0.0:
        parser.error("--frame-pooling pools the whole frames of a batch; give --whole-frame-probability P > 0")
    if args.average_from is not None and args.average_from < 1:
        parser.error(f"--average-from must be a step >= 1, got {args.average_from}")
    if args.average_from is not None and not args.val_data:
        parser.error("--average-from averages the weights of each validation; it needs --val-data")
    if not 1 <= args.sequence_gaps[0] <= args.sequence_gaps[1]:
        parser.error(f"--sequence-gaps must satisfy 1 <= LOW <= HIGH, got {args.sequence_gaps}")
    if args.max_tilt is not None:
        try:
            check_homography_conf({"max_tilt": args.max_tilt})
        except ValueError as exc:
            parser.error(f"--max-tilt: {exc}")
    if not 0.0 <= args.sequence_probability <= 1.0:
        parser.error(f"--sequence-probability must lie in [0, 1], got {args.sequence_probability}")
    for folder, _ in args.sequence_pairs:
        if not folder.is_dir():
            parser.error(f"--sequence-pairs {folder}: no such folder")
    if args.negative_memory < 0:
        parser.error(f"--negative-memory must be >= 0, got {args.negative_memory}")
    known_modules = list(AirCode().named_children()) if args.freeze else []
    for name in args.freeze:
        if name not in dict(known_modules):
            parser.error(f"--freeze {name}: not an AirCode module; modules: {', '.join(n for n, _ in known_modules)}")
    for name in ("positive_margin", "negative_margin"):
        value = getattr(args, name)
        if value is not None and not -1.0 <= value <= 1.0:
            parser.error(f"--{name.replace('_', '-')} is a cosine similarity: it must lie in [-1, 1], got {value}")
    if args.negative_temperature is not None and not args.negative_temperature >= 0.0:
        parser.error(f"--negative-temperature must be >= 0 (0 = the hardest negative), got {args.negative_temperature}")
    if args.lr_warmup < 0:
        parser.error(f"--lr-warmup must be >= 0, got {args.lr_warmup}")
    if args.init_weights is not None and not Path(args.init_weights).is_file():
        parser.error(f"--init-weights: {args.init_weights} is not a file")
    if args.init_weights is not None and args.resume:
        parser.error("--init-weights starts a new run; --resume continues one from its checkpoint (give one of them)")
    started = time.perf_counter()  # --max-minutes covers data setup too, not only the steps
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
        cv2.setNumThreads(args.threads)
    out_dir = Path(args.out) if args.out else None
    if args.resume and (out_dir is None or not (out_dir / "checkpoint_last.pt").is_file()):
        logger.error("--resume needs --out with a checkpoint_last.pt in it")
        return 2
    cache_dir = Path(args.cache_dir) if args.cache_dir else (out_dir.parent / ".cache" / "keypoints" if out_dir else None)
    run_lock = None  # held until the process exits: two trainers in one folder overwrite each other's checkpoints
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        try:
            run_lock = lock_folder(out_dir, RUN_LOCK_FILENAME)
        except FolderInUseError as exc:
            logger.error("run folder %s is in use by another training process (pid %s)", out_dir, exc.holder)
            return 2

    try:
        records = load_datasets(args.data, split="train")
        val_records = load_datasets(args.val_data, split="val") if args.val_data else []
    except DatasetError as exc:
        logger.error("%s", exc)
        return 2
    records, val_records = hold_out_validation(records, val_records, args.val_max_images)
    if args.mirror_images:
        records = mirror_records(records)  # after the hold-out: no validation image nor its mirror trains
        logger.info("added a mirrored copy of each of the %d training images", len(records) // 2)
    if not records:
        logger.error("no training images are left once the validation images are held out")
        return 2
    logger.info("training images: %d, validation images: %d", len(records), len(val_records))

    conf = conf_from_args(args)
    start = None  # --init-weights, read once
    if args.init_weights and not args.resume:
        try:
            start = load_weights(args.init_weights, keypoints=args.keypoints)
        except (WeightsError, ValueError) as exc:
            logger.error("--init-weights: %s", exc)
            return 2
        warning = whitened_start_warning(start[1], list(args.freeze))
        if warning:
            logger.warning(warning)
        # A fine-tune keeps its start's pooling and output powers unless --model-conf sets them.
        start_conf = dict(start[0].conf)
        inherited = {k: start_conf[k] for k in TENSORLESS_CONF if k in start_conf and k not in conf["model"]}
        if inherited:
            logger.info("model conf from --init-weights: %s", inherited)
        conf["model"].update(inherited)
    extractor_conf = {"weights_path": args.superpoint_weights} if args.keypoints == "superpoint" else {}
    try:
        extractor = build_keypoint_extractor(args.keypoints, **{**extractor_conf, **args.keypoint_conf})
    except (TypeError, ValueError) as exc:
        logger.error("--keypoint-conf %s: %s", json.dumps(args.keypoint_conf), exc)
        return 2
    try:
        trainer = Trainer(
            records,
            extractor=extractor,
            keypoints=args.keypoints,
            val_records=val_records,
            conf=conf,
            out_dir=out_dir,
            cache_dir=cache_dir,
            data_specs={"train": args.data, "val": args.val_data},
        )
    except CameraPathError as exc:
        logger.error("--sequence-pairs: %s", exc)
        return 2
    except ClassBatchError as exc:
        logger.error("--class-batches: %s", exc)
        return 2
    logger.info(
        "%d training images with objects, %d validation object pairs, setup %.1f s",
        len(trainer.images), len(trainer.val_pairs), trainer.setup_seconds,
    )
    if conf["class_batches"]:
        logger.info("class batches: %d categories with >= %d images each", len(trainer.class_images),
                    int(trainer.conf["class_batch_min_images"]))
    if args.resume:
        trainer.load_checkpoint(out_dir / "checkpoint_last.pt")
        logger.info("resumed at step %d", trainer.step)
    elif args.init_weights:
        try:
            trainer.load_initial_weights(args.init_weights, loaded=start)
        except ValueError as exc:
            logger.error("--init-weights: %s", exc)
            return 2
        logger.info("starting from weights %s", trainer.initialized_from["weights_id"])
    if args.max_minutes is not None:
        trainer.conf["max_minutes"] = max(args.max_minutes - (time.perf_counter() - started) / 60.0, 1e-3)
    summary = trainer.fit(progress=not args.no_progress)
    logger.info("summary: %s", json.dumps(_jsonable({k: summary[k] for k in ("steps", "stopped_by", "step_seconds_mean")})))
    for name in ("validation_initial", "validation_best", "validation_final", "validation_baseline_mean_descriptor"):
        if summary.get(name):
            logger.info("%s: %s", name, json.dumps(_jsonable(summary[name])))
    if args.export:
        weights_id, card_path = trainer.export(args.export, summary=summary, use_best=not args.export_last, try_mean=args.export_mean)
        logger.info("exported %s to %s (model card %s)", weights_id, args.export, card_path)
    if run_lock is not None:
        run_lock.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(train_main())
