"""Encoder benchmark: AirCode graph + sparsity encoder time per object and per frame, and key-point time.

    python bench/encoder.py                 # table (50 / 200 / 500 key-points, 8 objects per frame)
    python bench/encoder.py --json          # the same numbers as JSON on stdout
    python bench/encoder.py --quick --json  # tiny smoke run (CI)

Objects are real: RootSIFT key-points of COCO val2017 frames resized to VGA (640 x 480), each
frame one object, its key-points subsampled (or, if a frame has too few, resampled with
repetition) to the target count. For every key-point count it times, interleaved in random
order within each repetition (the CPU is shared, so every variant sees the same load):

    baseline   the plain ``AirCode.eval()`` forward over a padded batch (the unfused model)
    fp32/bf16/int8   ``AirCode.optimize_for_inference(precision).encode_packed`` (what the
               server runs; see EncoderPipeline(precision=...))
    fp32 plain pool  for weights with a centre weight (conf ``centre_sigma``): the same fp32
               copy pooling without it, what the weighting costs (not a candidate for the
               speed target: its descriptors are other weights')

each both batched (all objects of the frame in one call) and one-by-one (one call per object).
Times are medians over repetitions after warm-up; ratios are medians of ratios paired within a
repetition, so they are measured in the same run under the same load. Accuracy is the cosine of
each object's descriptor to the float32 baseline's (and the largest change of a pairwise
object similarity, relative to the spread of those similarities).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

ROOT = Path(__file__).resolve().parents[1]
# Read once, when torch loads its OpenMP runtime, so it is set before the import. With the
# default (active) policy, GNU OpenMP threads spin at every barrier; on a shared 2-core machine
# they burn the time slices the other thread needs, and a 2-thread forward ran 5-10x slower than
# with PASSIVE (measured here at load ~7). Set OMP_WAIT_POLICY=ACTIVE to measure the default.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
for sub in ("server", "schemas"):
    if str(ROOT / sub) not in sys.path:
        sys.path.insert(0, str(ROOT / sub))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from _datasets import VALIDATION_IMAGES  # bench/ is on sys.path when a script runs
from aircode_server.encoder.aircode import PRECISIONS, AirCode  # noqa: E402
from aircode_server.encoder.errors import WeightsError  # noqa: E402
from aircode_server.encoder.keypoints import build_keypoint_extractor  # noqa: E402
from aircode_server.encoder.regions import normalize_positions  # noqa: E402
from aircode_server.encoder.weights import default_weights_path, load_weights  # noqa: E402
from aircode_server.training.whiten import with_centre_sigma  # noqa: E402
from tqdm import tqdm  # noqa: E402

VGA = (640, 480)
PAPER_GPU_MS = 9.28  # AirCode paper, node encoding + graph + sparsity on a GPU
TARGET_MS_PER_OBJECT = 9.0  # at 200 key-points
TARGET_BATCH_SPEEDUP = 3.0  # 8 objects in one batch vs one at a time
COSINE_BAR = 0.99
PLAIN_POOL = "fp32 plain pool"  # the centre-weighted file's tensors pooled without the weight


def machine_info(threads: int) -> dict[str, Any]:
    model = platform.processor() or "unknown"
    flags: set[str] = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and model in ("unknown", "x86_64", ""):
                model = line.split(":", 1)[1].strip()
            elif line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
            if line.startswith("flags") and not flags:
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "cpu": model,
        "cores": cores,
        "isa": sorted(f for f in flags if f in {"avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_int8", "avx512_vnni"}),
        "torch": torch.__version__,
        "threads": threads,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default (active)"),
        "python": platform.python_version(),
        "load_average": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None,
    }


def load_model(weights: str | None) -> tuple[AirCode, dict[str, Any]]:
    """A weights file (save_weights format), a training checkpoint, or a seeded random init."""
    path = Path(weights) if weights else default_weights_path("sift")
    if path.is_file():
        try:
            model, info = load_weights(path, keypoints="sift")
            return model.eval(), {"weights_id": info.id, "trained": info.trained, "path": str(path)}
        except WeightsError:
            checkpoint = torch.load(path, map_location="cpu", weights_only=False)
            if not (isinstance(checkpoint, dict) and "model" in checkpoint and "model_conf" in checkpoint):
                raise
            # A training run's checkpoint (aircode_server.training): measure precision on the
            # weights being trained before they are exported.
            model = AirCode(checkpoint["model_conf"])
            model.load_state_dict(checkpoint["model"])
            step = checkpoint.get("step")
            return model.eval(), {"weights_id": f"checkpoint-step-{step}", "trained": bool(step), "path": str(path)}
    if weights:
        raise SystemExit(f"no weights file at {path}")
    torch.manual_seed(0)
    model = AirCode(descriptor_dim=128).eval()
    return model, {"weights_id": "random-init-seed-0", "trained": False, "path": None}


def vga_frames(images: Path, count: int) -> list[np.ndarray]:
    paths = sorted(images.glob("*.jpg"))[:count]
    if not paths:
        raise SystemExit(f"no .jpg images in {images}")
    frames = []
    for path in paths:
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        frames.append(cv2.resize(gray, VGA, interpolation=cv2.INTER_AREA))
    return frames


def time_extractor(extractor: Callable[[np.ndarray], dict], frames: list[np.ndarray], reps: int) -> dict[str, Any]:
    extractor(frames[0])  # warm-up (allocations, lazy init)
    times, counts = [], []
    for _ in range(reps):
        for frame in frames:
            start = time.perf_counter()
            out = extractor(frame)
            times.append(time.perf_counter() - start)
            counts.append(int(out["keypoints"].shape[0]))
    return {"ms_per_frame": 1000 * statistics.median(times), "keypoints_per_frame": float(np.median(counts)), "frames": len(times)}


def superpoint_random_extractor() -> Any:
    """SuperPoint with a seeded random init (no weights ship), built through the real extractor."""
    from aircode_server.encoder.superpoint import SuperPoint

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        state = SuperPoint().state_dict()
    handle = tempfile.NamedTemporaryFile(suffix=".pth", delete=False)
    handle.close()
    torch.save(state, handle.name)
    try:
        return build_keypoint_extractor("superpoint", weights_path=handle.name)
    finally:
        os.unlink(handle.name)


def object_sets(features: list[dict[str, np.ndarray]], sizes: list[int], seed: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """One real object per entry of ``sizes``, with exactly that many key-points (one VGA frame each)."""
    rng = np.random.default_rng(seed)
    width, height = VGA
    sets = []
    for j, size in enumerate(sizes):
        feat = features[j % len(features)]
        total = feat["keypoints"].shape[0]
        pick = rng.choice(total, size, replace=total < size)
        positions = normalize_positions(feat["keypoints"][pick], [0.0, 0.0, float(width), float(height)])
        sets.append((torch.from_numpy(positions), torch.from_numpy(feat["descriptors"][pick])))
    return sets


def accuracy(out: torch.Tensor, reference: torch.Tensor) -> dict[str, float]:
    cosine = (out * reference).sum(-1)
    off = ~torch.eye(len(out), dtype=torch.bool)
    sim, ref = (out @ out.T)[off], (reference @ reference.T)[off]
    spread = float(ref.max() - ref.min()) if len(ref) else 0.0
    return {
        "cosine_min": float(cosine.min()),
        "cosine_mean": float(cosine.mean()),
        "similarity_error_max": float((sim - ref).abs().max()) if len(ref) else 0.0,
        "similarity_spread": spread,
    }


def bench_size(
    model: AirCode,
    fused: dict[str, Any],
    sets: list[tuple[torch.Tensor, torch.Tensor]],
    reps: int,
    warmup: int,
    seed: int,
    progress: bool,
    label: int | str,
) -> list[dict[str, Any]]:
    """Time every (variant, mode) on one frame of objects; returns one row per variant."""
    batch = AirCode.pad(sets)
    singles = [AirCode.pad([s]) for s in sets]
    positions = torch.cat([p for p, _ in sets])
    descriptors = torch.cat([d for _, d in sets])
    counts = [int(p.shape[0]) for p, _ in sets]

    calls: dict[tuple[str, str], Callable[[], Any]] = {
        ("baseline", "batched"): lambda: model(batch)["descriptor"],
        ("baseline", "one_by_one"): lambda: [model(s)["descriptor"] for s in singles],
    }
    for name, inference in fused.items():
        calls[(name, "batched")] = lambda inference=inference: inference.encode_packed(positions, descriptors, counts)
        calls[(name, "one_by_one")] = lambda inference=inference: [
            inference.encode_packed(p, d, [int(p.shape[0])]) for p, d in sets
        ]
    keys = list(calls)
    times: dict[tuple[str, str], list[float]] = {k: [] for k in keys}
    # CPU time of this process (all its threads): the work itself, which other processes on a
    # shared machine inflate far less than the wall time (PASSIVE OpenMP threads sleep, not spin).
    cpu_times: dict[tuple[str, str], list[float]] = {k: [] for k in keys}
    rng = np.random.default_rng(seed)
    with torch.inference_mode():
        reference = model(batch)["descriptor"]
        outputs = {name: inference.encode_packed(positions, descriptors, counts) for name, inference in fused.items()}
        for _ in range(warmup):
            for key in keys:
                calls[key]()
        for _ in tqdm(range(reps), desc=f"{label} key-points", disable=not progress, leave=False):
            for index in rng.permutation(len(keys)):
                key = keys[index]
                start, cpu_start = time.perf_counter(), time.process_time()
                calls[key]()
                times[key].append(time.perf_counter() - start)
                cpu_times[key].append(time.process_time() - cpu_start)

    objects = len(sets)
    rows = []
    base_one = times[("baseline", "one_by_one")]
    for name in ["baseline", *fused]:
        one, bat = times[(name, "one_by_one")], times[(name, "batched")]
        row = {
            "keypoints": label,
            "objects": objects,
            "variant": name,
            "one_by_one_ms_per_object": 1000 * statistics.median(one) / objects,
            "batched_ms_per_object": 1000 * statistics.median(bat) / objects,
            "batched_ms_per_frame": 1000 * statistics.median(bat),
            "one_by_one_ms_per_frame": 1000 * statistics.median(one),
            "batched_min_ms_per_object": 1000 * min(bat) / objects,
            "batched_cpu_ms_per_object": 1000 * statistics.median(cpu_times[(name, "batched")]) / objects,
            "one_by_one_cpu_ms_per_object": 1000 * statistics.median(cpu_times[(name, "one_by_one")]) / objects,
            # Paired within a repetition: both ran back to back under the same load.
            "batch_speedup": statistics.median(o / b for o, b in zip(one, bat)),
            "batched_vs_baseline_one_by_one": statistics.median(o / b for o, b in zip(base_one, bat)),
            "reps": len(bat),
        }
        out = reference if name == "baseline" else outputs[name]
        row.update(accuracy(out.float(), reference))
        rows.append(row)
    return rows


def format_table(result: dict[str, Any]) -> str:
    m = result["machine"]
    lines = [
        f"machine: {m['cpu']}, {m['cores']} cores ({', '.join(m['isa'])}), torch {m['torch']}, "
        f"{m['threads']} threads, OMP_WAIT_POLICY={m['omp_wait_policy']}, load average at start {m['load_average']}",
        f"weights: {result['weights']['weights_id']} (trained={result['weights']['trained']}); "
        f"objects: real RootSIFT key-points of {result['config']['images']} VGA frames",
        "",
        "| key-points | variant | one-by-one ms/object | batched ms/object | batched ms/frame "
        f"({result['config']['objects']} obj) | batch speedup | vs baseline one-by-one | batched CPU ms/object | "
        "cosine vs fp32 (min) | max sim. error / spread |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["encoder"]:
        spread = r["similarity_spread"]
        # With objects all at one similarity (a collapsed random init, or only 2 objects) the ratio is noise.
        rel = f"{r['similarity_error_max'] / spread:.4f}" if spread > 1e-3 else "n/a"
        lines.append(
            f"| {r['keypoints']} | {r['variant']} | {r['one_by_one_ms_per_object']:.1f} | {r['batched_ms_per_object']:.1f} | "
            f"{r['batched_ms_per_frame']:.1f} | {r['batch_speedup']:.2f}x | {r['batched_vs_baseline_one_by_one']:.2f}x | "
            f"{r['batched_cpu_ms_per_object']:.1f} | "
            f"{r['cosine_min']:.5f} | {rel} |"
        )
    lines.append("")
    lines.append("| key-points per VGA frame | extractor | ms/frame | key-points found (median) |")
    lines.append("|---|---|---:|---:|")
    for name, k in result["keypoints"].items():
        lines.append(f"| up to 2048 | {name} | {k['ms_per_frame']:.1f} | {k['keypoints_per_frame']:.0f} |")
    t = result["targets"]
    if t:
        lines.append("")
        lines.append(
            f"target at 200 key-points: <= {TARGET_MS_PER_OBJECT} ms/object (paper GPU {PAPER_GPU_MS} ms): "
            f"best accurate variant {t['best_variant']} {t['best_ms_per_object']:.1f} ms -> {'met' if t['time_met'] else 'NOT met'}; "
            f"batch speedup {t['best_batch_speedup']:.2f}x (>= {TARGET_BATCH_SPEEDUP}x "
            f"{'met' if t['speedup_met'] else 'NOT met'}), vs baseline one-by-one {t['best_vs_baseline']:.2f}x"
        )
    return "\n".join(lines)


def targets(rows: list[dict[str, Any]]) -> dict[str, Any]:
    at200 = [r for r in rows if r["keypoints"] == 200 and r["variant"] not in ("baseline", PLAIN_POOL)
             and r["cosine_min"] >= COSINE_BAR]
    if not at200:
        return {}
    best = min(at200, key=lambda r: r["batched_ms_per_object"])
    return {
        "best_variant": best["variant"],
        "best_ms_per_object": best["batched_ms_per_object"],
        "best_batch_speedup": best["batch_speedup"],
        "best_vs_baseline": best["batched_vs_baseline_one_by_one"],
        "time_met": best["batched_ms_per_object"] <= TARGET_MS_PER_OBJECT,
        "speedup_met": best["batch_speedup"] >= TARGET_BATCH_SPEEDUP,
        "cosine_bar": COSINE_BAR,
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny smoke run (CI): 2 objects of 16 key-points, 2 reps")
    parser.add_argument("--json", action="store_true", help="print JSON instead of the table")
    parser.add_argument("--sizes", type=int, nargs="+", default=[50, 200, 500], help="key-points per object")
    parser.add_argument("--objects", type=int, default=8, help="objects per frame")
    parser.add_argument("--precisions", nargs="+", default=list(PRECISIONS), choices=list(PRECISIONS))
    parser.add_argument("--reps", type=int, default=10, help="timed repetitions per variant (median)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed repetitions first")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--images", type=Path, default=VALIDATION_IMAGES, help="folder of .jpg frames")
    parser.add_argument("--weights", default=None, help="AirCode weights file or training checkpoint (default: the shipped file, else random init)")
    parser.add_argument("--no-mixed", dest="mixed", action="store_false", help="skip the frame of mixed object sizes")
    parser.add_argument("--no-superpoint", action="store_true", help="skip the SuperPoint extraction timing")
    args = parser.parse_args(argv)
    if args.quick:
        args.sizes, args.objects, args.reps, args.warmup = [16], 2, 2, 1
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as the server does (EncoderPipeline(flush_denormal=True))
    progress = not args.json and sys.stderr.isatty()

    model, weights = load_model(args.weights)
    fused = {p: model.optimize_for_inference(p) for p in args.precisions}
    if model.centre_sigma:
        fused[PLAIN_POOL] = with_centre_sigma(model, 0.0).optimize_for_inference("fp32")
    frames = vga_frames(args.images, 2 if args.quick else args.objects)
    sift = build_keypoint_extractor("sift")
    features = [sift(frame) for frame in frames]
    keypoint_times = {"sift": time_extractor(sift, frames, 1 if args.quick else 3)}
    if not args.no_superpoint:
        keypoint_times["superpoint (random weights)"] = time_extractor(superpoint_random_extractor(), frames[:2], 1 if args.quick else 2)

    rows = []
    for seed, size in enumerate(args.sizes):
        sets = object_sets(features, [size] * args.objects, seed)
        rows.extend(bench_size(model, fused, sets, args.reps, args.warmup, seed, progress, size))
    if args.mixed:
        # Real frames hold objects of different sizes: this runs the ragged (per-object) attention.
        low = min(args.sizes) if min(args.sizes) < max(args.sizes) else max(1, max(args.sizes) // 2)
        sizes = [int(v) for v in np.linspace(low, max(args.sizes), args.objects).round()]
        label = f"mixed {sizes[0]}-{sizes[-1]}"
        sets = object_sets(features, sizes, len(args.sizes))
        rows.extend(bench_size(model, fused, sets, args.reps, args.warmup, len(args.sizes), progress, label))
    result = {
        "machine": machine_info(args.threads),
        "weights": weights,
        "config": {
            "sizes": args.sizes,
            "objects": args.objects,
            "reps": args.reps,
            "warmup": args.warmup,
            "precisions": args.precisions,
            "images": str(args.images),
            "quick": args.quick,
        },
        "encoder": rows,
        "keypoints": keypoint_times,
        "targets": targets(rows),
    }
    print(json.dumps(result, indent=2) if args.json else format_table(result))
    return result


if __name__ == "__main__":
    main()
