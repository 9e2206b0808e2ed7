"""Results -> markdown tables, the PR-curve and AP figures, and pictures of what each method matched."""

from __future__ import annotations

from pathlib import Path

METHOD_LABELS = {
    "aircode": "AirCode (trained)",
    "aircode_random": "AirCode (random init)",
    "meanpool": "mean-pooled RootSIFT",
    "vlad": "VLAD",
}


def _label(name: str) -> str:
    if name.startswith("aircode:"):  # eval --compare-weights NAME=PATH
        return f"AirCode ({name.split(':', 1)[1]})"
    return METHOD_LABELS.get(name, name)


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def _recall_cell(r: dict, k: int) -> str:
    """'40.0 (6/15)': recall@k and its hit count where the results carry one."""
    if f"hits@{k}" not in r:
        return _pct(r[f"recall@{k}"])
    return f"{_pct(r[f'recall@{k}'])} ({r[f'hits@{k}']}/{r['num_queries']})"


def _interval(ci: list[float]) -> str:
    return f"[{_pct(ci[0])}, {_pct(ci[1])}]"


def _bootstrap_lines(gaps: list[str], boot: list[dict], methods: list[str]) -> str:
    """One paragraph: every AP's bootstrap interval per d, and the reference's lead on each other method."""
    b0 = boot[0]
    conf = f"{100 * b0['confidence']:g} %"
    text = (f"AP {conf} intervals ({b0['resamples']} paired bootstrap resamples of the frame pairs, seed {b0['seed']}), "
            f"d = {'/'.join(gaps)}: " + "; ".join(
                f"{_label(m)} " + " / ".join(_interval(b["ap_ci"][m]) for b in boot) for m in methods if m in b0["ap_ci"]))
    ref = b0.get("reference")
    others = [m for m in methods if m in b0.get("vs_reference", {})]
    if others:
        text += (f". {_label(ref)} minus each other method ({conf} interval; share of resamples where {_label(ref)} "
                 "is ahead): " + "; ".join(
                     f"{_label(m)} " + " / ".join(
                         f"{_interval(b['vs_reference'][m]['difference_ci'])} ({100 * b['vs_reference'][m]['share_reference_ahead']:.0f} %)"
                         for b in boot)
                     for m in others))
    return text + "."


def _sign_test_lines(reloc: dict) -> list[str]:
    """Per set: the recall intervals and the exact sign tests of the reference against each method."""
    out = []
    for ds, r in reloc.items():
        st = r.get("statistics")
        if not st or not st.get("paired"):
            continue
        ref = st["reference"]
        conf = f"{100 * st['confidence']:g} %"
        ks = list(next(iter(st["paired"].values())))
        cis = "; ".join(
            f"{_label(m)} " + " / ".join(_interval(res[f"ci@{k}"]) for k in ks)
            for m, res in r["methods"].items() if f"ci@{ks[0]}" in res
        )
        tests = "; ".join(
            f"{_label(m)} " + " / ".join(
                f"{t[k]['only_reference']} vs {t[k]['only_other']}, p = {t[k]['p_value']:.2f}" for k in ks)
            for m, t in st["paired"].items()
        )
        line = (f"- {ds}, R@{'/R@'.join(ks)}: Wilson {conf} intervals {cis}. Queries only {_label(ref)} finds vs only "
                f"the other finds (exact two-sided sign test): {tests}.")
        boot = st.get("mAP")
        if boot and boot.get("ci"):
            line += (f" mAP {100 * boot['confidence']:g} % intervals ({boot['resamples']} paired bootstrap resamples of the "
                     f"queries, seed {boot['seed']}): " + "; ".join(f"{_label(m)} {_interval(ci)}" for m, ci in boot["ci"].items()))
            if boot.get("vs_reference"):
                line += (f"; {_label(ref)} minus each other method (share of resamples where {_label(ref)} is ahead): "
                         + "; ".join(f"{_label(m)} {_pct(v['diff'])} {_interval(v['ci'])} ({100 * v['share_ahead']:.0f} %)"
                                     for m, v in boot["vs_reference"].items()))
            line += "."
        out.append(line)
    return out


def markdown_report(results: dict) -> str:
    """Tables: per matching dataset AP / F1@threshold per gap; relocalization recall@1/@5."""
    cfg = results.get("config", {})
    lines = ["# aircode-db evaluation", ""]
    precision = cfg.get("aircode_precision", "fp32")  # results written before the option: fp32
    lines.append(f"- weights: `{cfg.get('weights_id')}` (trained: {cfg.get('trained')}); AirCode arithmetic: {precision}")
    lines.append(
        f"- key-points: `{cfg.get('keypoints')}`; gaps d = {cfg.get('gaps')}: frame t is paired with frame t+d "
        "(the paper's 'd-1 frames apart' read as d-1 frames between them; d=1 = consecutive frames)"
    )
    for name, thr in cfg.get("thresholds", {}).items():
        shown = "-" if thr["threshold"] is None else f"{thr['threshold']:.4f}"
        lines.append(f"- threshold {_label(name)}: {shown} ({thr['source']})")
    for note in results.get("notes", []):
        lines.append(f"- {note}")
    lines.append("")
    lines.append(
        "Numbers are percentages. AP = area under the precision-recall curve (step sum). "
        "F1@thr = F1 of `cosine > threshold` at the method's operating threshold (chosen on validation data, "
        "never on these sets). best F1 = the maximum over thresholds on the test pairs themselves (an oracle upper bound)."
    )
    lines.append("")
    for ds, res in results.get("matching", {}).items():
        gaps = list(res["gaps"])
        methods = list(next(iter(res["gaps"].values()))["methods"]) if gaps else []
        lines.append(f"## {ds}: object matching")
        lines.append("")
        lines.append(
            f"{res['objects_encoded']} objects encoded, {res['objects_skipped']} skipped "
            f"({', '.join(f'{k}: {v}' for k, v in res['skip_reasons'].items()) or 'none'}); {res['frames_used']} frames used."
        )
        lines.append("")
        header = "| method | " + " | ".join(f"AP d={d} | F1@thr d={d} | best F1 d={d}" for d in gaps) + " |"
        lines.append(header)
        lines.append("|" + "---|" * (1 + 3 * len(gaps)))
        for m in methods:
            cells = []
            for d in gaps:
                r = res["gaps"][d]["methods"][m]
                cells += [_pct(r["ap"]), _pct(r.get("at_threshold", {}).get("f1")), _pct(r["best_f1"]["f1"])]
            lines.append(f"| {_label(m)} | " + " | ".join(cells) + " |")
        per_seq = next(iter(res["gaps"].values())).get("per_sequence") if gaps else None
        if per_seq:
            lines.append("")
            lines.append("Per sequence, AP: " + "; ".join(
                f"{name}: " + ", ".join(
                    f"{_label(m)} " + "/".join(_pct(res["gaps"][d]["per_sequence"][name]["ap"][m]) for d in gaps)
                    for m in methods
                )
                for name in per_seq
            ) + f" (d = {'/'.join(gaps)})")
        overlap = [res["gaps"][d].get("overlapping_negatives") for d in gaps]
        if gaps and all(o is not None for o in overlap) and any(o["num_pairs"] for o in overlap):
            lines.append("")
            lines.append(
                f"Negative pairs whose boxes overlap (IoU > {overlap[0]['iou']:g}, e.g. people side by side): "
                + "/".join(str(o["num_pairs"]) for o in overlap)
                + " of " + "/".join(str(res["gaps"][d]["num_pairs"] - res["gaps"][d]["num_positives"]) for d in gaps)
                + "; AP without them: " + ", ".join(
                    f"{_label(m)} " + "/".join(_pct(o["ap_without"].get(m)) for o in overlap) for m in methods
                ) + f" (d = {'/'.join(gaps)})"
            )
        boot = [res["gaps"][d].get("bootstrap") for d in gaps]
        if gaps and all(b and b.get("ap_ci") for b in boot):
            lines.append("")
            lines.append(_bootstrap_lines(gaps, boot, methods))
        pairs = ", ".join(
            f"d={d}: {g['num_frame_pairs']} frame pairs, {g['num_pairs']} object pairs, {g['num_positives']} positive"
            for d, g in res["gaps"].items()
        )
        lines.append("")
        lines.append(pairs)
        lines.append("")
    if results.get("relocalization"):
        lines.append("## Relocalization (whole-frame descriptor, no geometric verification)")
        lines.append("")
        if any("grid" in r for r in results["relocalization"].values()):
            lines.append("'grid NxN' columns (a diagnostic, `--reloc-grid N`): every image is its whole frame plus N x N boxes, "
                         "and database images are ranked by the service's relocalization rule (sum over query regions of the "
                         "best similarity to the image's regions, no threshold).")
            lines.append("")
        dsets = list(results["relocalization"])
        with_map = all("mAP" in r for res in results["relocalization"].values() for r in res["methods"].values())
        lines.append("| method | " + " | ".join(f"{ds} R@1 | {ds} R@5" + (f" | {ds} mAP" if with_map else "")
                                              for ds in dsets) + " |")
        lines.append("|" + "---|" * (1 + (3 if with_map else 2) * len(dsets)))
        methods = list(next(iter(results["relocalization"].values()))["methods"])
        for m in methods:
            cells = []
            for ds in dsets:
                r = results["relocalization"][ds]["methods"][m]
                cells += [_recall_cell(r, 1), _recall_cell(r, 5), *([_pct(r["mAP"])] if with_map else [])]
            lines.append(f"| {_label(m)} | " + " | ".join(cells) + " |")
        lines.append("")
        tests = _sign_test_lines(results["relocalization"])
        if tests:
            lines += tests
            lines.append("")
        for ds, r in results["relocalization"].items():
            lines.append(f"- {ds}: {r['num_queries']} queries, {r['num_database']} database images. " + " ".join(r["notes"]))
        lines.append("")
    if results.get("calibration"):
        lines.append("## Threshold calibration (validation data)")
        lines.append("")
        lines.append("| method | threshold | F1 | AP | pairs | positives |")
        lines.append("|---|---|---|---|---|---|")
        for m, c in results["calibration"].items():
            lines.append(
                f"| {_label(m)} | {c['threshold']:.4f} | {_pct(c['f1'])} | {_pct(c['ap'])} | {c['num_pairs']} | {c['num_positives']} |"
            )
        lines.append("")
    if results.get("timing_s"):
        lines.append("Run time (s): " + ", ".join(f"{k} {v:.1f}" for k, v in results["timing_s"].items()))
        lines.append("")
    return "\n".join(lines)


def write_figure(fig, path: Path, *, dpi: int, top: float = 1.0, **savefig) -> Path:
    """Lay ``fig`` out (its panels below ``top`` of its height, room for a title above), write it to
    ``path`` (folders made) and close it: every figure and picture of the eval and the trainer."""
    import matplotlib.pyplot as plt

    fig.tight_layout(rect=(0, 0, 1, top))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, **savefig)
    plt.close(fig)
    return path


def _save_figure(fig, axes, has_matching: bool, path: Path) -> Path:
    """Write a per-matching-dataset figure (a note in its place when there is none) and close it."""
    if not has_matching:
        axes[0][0].text(0.5, 0.5, "no matching datasets evaluated", ha="center", va="center")
    return write_figure(fig, path, dpi=110)


def plot_pr_curves(results: dict, path: Path, gaps_to_plot: tuple[int, ...] | None = None) -> Path:
    """One subplot per matching dataset; per method the PR curve at the smallest and largest gap."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    matching = results.get("matching", {})
    n = max(1, len(matching))
    fig, axes = plt.subplots(1, n, figsize=(5 * n, 4.4), squeeze=False)
    colors = {}
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (ds, res) in zip(axes[0], matching.items()):
        gaps = [int(d) for d in res["gaps"]]
        chosen = (gaps_to_plot or tuple(sorted({min(gaps), max(gaps)}))) if gaps else ()
        styles = ["-", "--", ":", "-."]
        for gi, d in enumerate(g for g in chosen if str(g) in res["gaps"]):
            for m, r in res["gaps"][str(d)]["methods"].items():
                color = colors.setdefault(m, palette[len(colors) % len(palette)])
                curve = r["curve"]
                ax.plot(
                    curve["recall"], curve["precision"], styles[gi % len(styles)], color=color,
                    label=f"{_label(m)} d={d} (AP {100 * r['ap']:.1f})", linewidth=1.4,
                )
        ax.set_title(ds)
        ax.set_xlabel("recall")
        ax.set_ylabel("precision")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower left")
    return _save_figure(fig, axes, bool(matching), path)


def plot_ap_by_gap(results: dict, path: Path) -> Path:
    """One subplot per matching dataset: each method's AP against the gap d, with its bootstrap
    95 % interval as an error bar where the results carry one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    matching = results.get("matching", {})
    n = max(1, len(matching))
    fig, axes = plt.subplots(1, n, figsize=(5 * n, 4.0), squeeze=False)
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    colors: dict[str, str] = {}
    for ax, (ds, res) in zip(axes[0], matching.items()):
        gaps = list(res["gaps"])
        methods = list(res["gaps"][gaps[0]]["methods"]) if gaps else []
        for mi, m in enumerate(methods):
            color = colors.setdefault(m, palette[len(colors) % len(palette)])
            x = [int(d) + 0.12 * (mi - (len(methods) - 1) / 2) for d in gaps]  # side by side, not on top
            ap = [100 * res["gaps"][d]["methods"][m]["ap"] for d in gaps]
            cis = [res["gaps"][d].get("bootstrap", {}).get("ap_ci", {}).get(m) for d in gaps]
            if all(ci is not None for ci in cis):
                err = [[a - 100 * ci[0] for a, ci in zip(ap, cis)], [100 * ci[1] - a for a, ci in zip(ap, cis)]]
                ax.errorbar(x, ap, yerr=err, fmt="o-", color=color, capsize=3, linewidth=1.2, markersize=4, label=_label(m))
            else:
                ax.plot(x, ap, "o-", color=color, linewidth=1.2, markersize=4, label=_label(m))
        ax.set_title(f"{ds}: AP by frame gap" + (" (95 % bootstrap intervals)" if gaps and "bootstrap" in res["gaps"][gaps[0]] else ""),
                     fontsize=9)
        ax.set_xlabel("frame gap d")
        ax.set_ylabel("AP (%)")
        ax.set_xticks([int(d) for d in gaps])
        ax.set_ylim(0, 101)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower left")
    return _save_figure(fig, axes, bool(matching), path)


# ---------------------------------------------------------------- pictures of what was matched

GOOD, BAD = "#1a9850", "#d73027"  # a correct / a wrong match


def _save_picture(fig, path: Path, title_lines: int) -> Path:
    """Write a picture of photos as JPEG (a PNG of them is ~10x larger), its title's lines kept clear of
    the panels, and close it."""
    return write_figure(fig, path, dpi=100, top=1 - 0.2 * title_lines / fig.get_figheight(), pil_kwargs={"quality": 85})


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_").lower() or "dataset"


def _thumbnail(path: str, height: int, crop: list[float] | None = None, max_width: int | None = None):
    """(RGB array ``height`` pixels high, or ``max_width`` wide where that is smaller, of the image or of
    its ``crop`` box, (factor, x0, y0)): a pixel (x, y) of the image lies at ((x - x0) * factor,
    (y - y0) * factor) in the array."""
    import numpy as np
    from PIL import Image

    with Image.open(path) as img:
        img = img.convert("RGB")
        x0, y0 = 0, 0
        if crop is not None:
            x0, y0 = max(0, int(crop[0])), max(0, int(crop[1]))
            img = img.crop((x0, y0, min(img.width, int(np.ceil(crop[2]))), min(img.height, int(np.ceil(crop[3])))))
        factor = height / img.height if max_width is None else min(height / img.height, max_width / img.width)
        img = img.resize((max(1, round(img.width * factor)), max(1, round(img.height * factor))))
        return np.asarray(img), (factor, x0, y0)


def _objects_box(objects: list[dict], margin: float = 0.25) -> list[float]:
    """The union of the objects' boxes grown by ``margin`` of its size on every side (a match picture
    shows where the objects are, not the whole frame)."""
    x0, y0 = min(o["bbox"][0] for o in objects), min(o["bbox"][1] for o in objects)
    x1, y1 = max(o["bbox"][2] for o in objects), max(o["bbox"][3] for o in objects)
    dx, dy = margin * (x1 - x0), margin * (y1 - y0)
    return [x0 - dx, y0 - dy, x1 + dx, y1 + dy]


def _threshold(results: dict, dataset_result: dict, method: str, gap: int) -> float:
    """The method's operating threshold in the run; the oracle's best-F1 one where it has none."""
    thr = results.get("config", {}).get("thresholds", {}).get(method, {}).get("threshold")
    if thr is None:
        thr = dataset_result["gaps"][str(gap)]["methods"][method]["best_f1"]["threshold"]
    return float(thr)


def best_matches(scores: list[list[float]], threshold: float) -> list[tuple[int, int, float]]:
    """(first frame's object, second frame's object, score) for each object of the first frame whose
    most similar object of the second scores at least ``threshold``: the pairs a match picture draws."""
    out = []
    for i, row in enumerate(scores):
        if row:
            j = max(range(len(row)), key=lambda k: (row[k], -k))
            if row[j] >= threshold:
                out.append((i, j, float(row[j])))
    return out


def _pair_canvas(first: dict, second: dict, height: int):
    """The picture of a frame pair -> (RGB canvas, object boxes to draw, (first's, second's) object
    anchors in canvas pixels, where match lines start and end). Objects of one image each side (one
    camera, MOT): the two frames side by side, cut to the box round all their objects, anchors at the
    boxes' centres; objects of several images (a pooled set, DAVIS): each object's box cut from its own
    image, the first frame's in a column on the left, the second's on the right, anchors at the edges
    facing the other column."""
    import numpy as np

    single = all(o["image"] == side["image"] for side in (first, second) for o in side["objects"])
    if single:
        crop = _objects_box([*first["objects"], *second["objects"]])  # one camera: the same box in both
        (left, tl), (right, tr) = (_thumbnail(side["image"], height, crop) for side in (first, second))
        boxes, anchors = [], []
        for side, (factor, x0, y0), dx in ((first, tl, 0), (second, tr, left.shape[1])):
            mine = [[(b[0] - x0) * factor + dx, (b[1] - y0) * factor, (b[2] - x0) * factor + dx, (b[3] - y0) * factor]
                    for b in (o["bbox"] for o in side["objects"])]
            boxes += mine
            anchors.append([((b[0] + b[2]) / 2, (b[1] + b[3]) / 2) for b in mine])
        return np.concatenate([left, right], axis=1), boxes, anchors
    cell_h, cell_w, gap = 72, 120, 240
    rows = max(len(first["objects"]), len(second["objects"]))
    canvas = np.full((rows * cell_h, 2 * cell_w + gap, 3), 255, np.uint8)
    anchors = []
    for col, side in enumerate((first, second)):
        x_cell = col * (cell_w + gap)
        mine = []
        for r, obj in enumerate(side["objects"]):
            thumb, _ = _thumbnail(obj["image"], cell_h - 6, obj["bbox"], max_width=cell_w - 6)
            h, w = thumb.shape[:2]
            top, left = r * cell_h + (cell_h - h) // 2, x_cell + (cell_w - w) // 2
            canvas[top : top + h, left : left + w] = thumb
            mine.append((x_cell + (cell_w if col == 0 else 0), r * cell_h + cell_h / 2))
        anchors.append(mine)
    return canvas, [], anchors


def plot_match_examples(results: dict, out_dir: Path, height: int = 300) -> list[Path]:
    """``matches_<dataset>.jpg`` per matching dataset with an example pair (protocol.evaluate_matching's
    ``example``: at the largest gap, the frame pair with the most objects on both sides): one row per
    method, the two frames side by side with every object's box, and a line from each object of the
    first frame to its most similar object of the second where that similarity reaches the method's
    threshold, green where both are the same track and red where not, with its score."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for ds, res in results.get("matching", {}).items():
        ex = res.get("example")
        if not ex:
            continue
        first, second = ex["frames"]
        canvas, boxes, anchors = _pair_canvas(first, second, height)
        methods = list(ex["scores"])
        width_in = 11.0 if canvas.shape[1] > canvas.shape[0] else 6.0
        row_in = width_in * canvas.shape[0] / canvas.shape[1] + 0.45
        fig, axes = plt.subplots(len(methods), 1, figsize=(width_in, row_in * len(methods)), squeeze=False)
        for ax, m in zip(axes[:, 0], methods):
            ax.imshow(canvas)
            for x0, y0, x1, y1 in boxes:
                ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor="white", linewidth=0.8))
            thr = _threshold(results, res, m, ex["gap"])
            drawn = best_matches(ex["scores"][m], thr)
            right_ids = {o["identity"] for o in second["objects"]}
            correct = 0
            for i, j, score in drawn:
                a, b = first["objects"][i], second["objects"][j]
                same = a["identity"] == b["identity"]
                correct += same
                (xa, ya), (xb, yb) = anchors[0][i], anchors[1][j]
                ax.plot([xa, xb], [ya, yb], color=GOOD if same else BAD, linewidth=1.3)
                ax.text((xa + xb) / 2, (ya + yb) / 2, f"{score:.2f}", fontsize=6, color="white",
                        bbox={"facecolor": GOOD if same else BAD, "edgecolor": "none", "pad": 1})
            unmatched = sum(o["identity"] in right_ids for o in first["objects"]) - correct
            ax.set_title(f"{_label(m)} (threshold {thr:.3f}): {correct} of {len(drawn)} drawn matches correct, "
                         f"{unmatched} objects seen again not found", fontsize=8)
            ax.axis("off")
        fig.suptitle(f"{ds}, {ex['sequence']}: frame {first['frame']} against frame {second['frame']} (d = {ex['gap']})",
                     fontsize=9)
        paths.append(_save_picture(fig, Path(out_dir) / f"matches_{_slug(ds)}.jpg", title_lines=1))
    return paths


def plot_relocalization_examples(results: dict, out_dir: Path, max_queries: int = 16, height: int = 140) -> list[Path]:
    """``relocalization_<dataset>.jpg`` per whole-frame relocalization set: a row per query (its first
    ``max_queries``), the query, then each method's first-ranked database image framed green where it
    shows the query's place and red where not, with its score."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for ds, res in results.get("relocalization", {}).items():
        images = res.get("images")
        methods = [m for m, r in res.get("methods", {}).items() if "top1" in r]
        if not images or not methods:
            continue
        queries = list(range(min(max_queries, len(images["queries"]))))
        cols = 1 + len(methods)
        fig, axes = plt.subplots(len(queries), cols, figsize=(2.0 * cols, 1.6 * len(queries) + 0.5), squeeze=False)
        for row, q in zip(axes, queries):
            cells = [(images["queries"][q], "query", None)]
            for m in methods:
                top = res["methods"][m]["top1"][q]
                cells.append((images["database"][top["index"]], f"{_label(m)}: {top['score']:.3f}", top["correct"])
                             if top else (None, f"{_label(m)}: nothing", False))
            for ax, (path, caption, correct) in zip(row, cells):
                if path is not None:
                    ax.imshow(_thumbnail(path, height)[0])
                ax.set_xticks([])
                ax.set_yticks([])
                ax.set_title(caption, fontsize=6)
                if correct is not None:
                    for spine in ax.spines.values():
                        spine.set_edgecolor(GOOD if correct else BAD)
                        spine.set_linewidth(3)
        hits = {m: sum(bool(t and t["correct"]) for t in res["methods"][m]["top1"]) for m in methods}
        fig.suptitle(f"{ds}: each query's first-ranked image (green: the query's place, red: another)"
                     + (f", the first {len(queries)} queries" if len(queries) < len(images["queries"]) else "")
                     + "\nfirst-ranked right: " + ", ".join(f"{_label(m)} {hits[m]} of {len(images['queries'])}" for m in methods),
                     fontsize=8)
        paths.append(_save_picture(fig, Path(out_dir) / f"relocalization_{_slug(ds)}.jpg", title_lines=2))
    return paths
