"""The ``aircode-db`` command line: serve, demo, train, eval, keys, backup, restore."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    from aircode_server.app import create_app
    from aircode_server.config import Settings

    overrides = {"data_dir": Path(args.data_dir)}
    if args.keypoints:
        overrides["keypoints"] = args.keypoints
    if args.weights:
        overrides["weights_path"] = Path(args.weights)
    if args.allow_untrained:
        overrides["allow_untrained"] = True
    settings = Settings(**overrides)
    from aircode_server.ops_cli import check_bind_allowed
    from aircode_server.observability import configure_logging

    configure_logging(settings.log_level, json_logs=settings.json_logs)
    if not check_bind_allowed(args.host, settings.data_dir, insecure=args.insecure):
        return 2
    app = create_app(settings)
    # access_log=False: the request middleware writes one JSON line per request instead.
    uvicorn.run(app, host=args.host, port=args.port, log_level=settings.log_level, timeout_graceful_shutdown=30,
                access_log=False, log_config=None)
    return 0


def _demo(args: argparse.Namespace) -> int:
    from aircode_server.demo import run_demo

    return run_demo(out=Path(args.out), keep=args.keep, photos=args.photos)


def _plot_training(args: argparse.Namespace) -> int:
    from aircode_server.training.curves import plot_training_curves

    run = Path(args.run)
    history = run / "history.jsonl" if run.is_dir() else run
    if not history.is_file():
        print(f"aircode-db plot-training: no history at {history} (give a run folder of 'aircode-db train --out' "
              "or its history.jsonl)", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else history.parent / "training_curves.png"
    if plot_training_curves(history, out) is None:
        print(f"aircode-db plot-training: {history} holds no step and no validation yet", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


def _train(argv: list[str]) -> int:
    from aircode_server.training.train import train_main

    return train_main(argv)


def _average(argv: list[str]) -> int:
    from aircode_server.training.average import average_main

    return average_main(argv)


def _whiten(argv: list[str]) -> int:
    from aircode_server.training.whiten import whiten_main

    return whiten_main(argv)


def _scale_positions(argv: list[str]) -> int:
    from aircode_server.training.positions import scale_positions_main

    return scale_positions_main(argv)


def _object_scales(argv: list[str]) -> int:
    from aircode_server.training.object_scales import object_scales_main

    return object_scales_main(argv)


def _whiten_frames(argv: list[str]) -> int:
    from aircode_server.training.frame_whiten import whiten_frames_main

    return whiten_frames_main(argv)


def _eval(argv: list[str]) -> int:
    from aircode_server.evaluation.run import eval_main

    return eval_main(argv)


def _ingest(argv: list[str]) -> int:
    from aircode_client.ingest import main as ingest_main

    return ingest_main(argv)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="aircode-db", description="AirCode object-descriptor database for robots")
    sub = parser.add_subparsers(dest="command", required=True)

    s = sub.add_parser("serve", help="run the HTTP server (embedded SQLite + FAISS in --data-dir)")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.add_argument("--data-dir", default="./aircode-data")
    s.add_argument("--keypoints", choices=["sift", "superpoint"], default=None)
    s.add_argument("--weights", default=None, help="AirCode weights file (default: the shipped one)")
    s.add_argument("--allow-untrained", action="store_true", help="development only: random encoder weights")
    s.add_argument("--insecure", action="store_true",
                   help="allow a non-loopback --host with no API keys (open to anyone who can reach it)")
    s.set_defaults(func=_serve)

    from aircode_server.ops_cli import add_ops_commands

    add_ops_commands(sub)  # keys, backup, restore

    d = sub.add_parser("demo", help="start a server, ingest sample frames, query changed views, draw matches")
    d.add_argument("--out", default="aircode-demo", help="folder for the demo's PNG and data")
    d.add_argument("--keep", action="store_true", help="keep the demo's data directory")
    d.add_argument("--photos", default=None,
                   help="coco128-style folder of photos with YOLO-seg labels (default: ../shared/datasets/coco128 "
                        "if present, else rendered scenes); 'none' forces rendered scenes")
    d.set_defaults(func=_demo)

    sub.add_parser("train", help="train AirCode weights (see 'aircode-db train --help')", add_help=False)
    p = sub.add_parser("plot-training", help="draw a training run's curves (losses, similarities, validation APs) "
                       "from its history.jsonl; the trainer redraws them at every validation")
    p.add_argument("run", help="run folder of 'aircode-db train --out', or its history.jsonl")
    p.add_argument("--out", default=None, help="PNG to write (default: training_curves.png beside the history)")
    p.set_defaults(func=_plot_training)
    sub.add_parser("eval", help="evaluate matching and relocalization (see 'aircode-db eval --help')", add_help=False)
    sub.add_parser("average-weights", help="element-wise mean of weights files, scored on validation "
                   "(see 'aircode-db average-weights --help')", add_help=False)
    sub.add_parser("whiten", help="learned whitening of trained weights, folded into the output layer "
                   "(see 'aircode-db whiten --help')", add_help=False)
    sub.add_parser("scale-positions", help="scale the key-point positions trained weights read, chosen on validation "
                   "(see 'aircode-db scale-positions --help')", add_help=False)
    sub.add_parser("whiten-frames", help="whole frames' own learned whitening, chosen on validation frames "
                   "(see 'aircode-db whiten-frames --help')", add_help=False)
    sub.add_parser("object-scales", help="score objects described at several image scales on validation and record "
                   "their match thresholds on the model card (see 'aircode-db object-scales --help')", add_help=False)
    sub.add_parser("ingest", help="post a recorded image sequence to a server, poses from a TUM trajectory "
                   "(see 'aircode-db ingest --help'; also aircode-ingest, with the SDK alone)", add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    # Busy-waiting OpenMP threads starve each other on small shared machines (measured 5-10x
    # slower encoder with the default policy); must be set before torch is imported.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    argv = list(sys.argv[1:] if argv is None else argv)
    # These subcommands own their argument parsers.
    own = {"train": _train, "eval": _eval, "average-weights": _average, "whiten": _whiten,
           "scale-positions": _scale_positions, "whiten-frames": _whiten_frames, "object-scales": _object_scales,
           "ingest": _ingest}
    if argv and argv[0] in own:
        return own[argv[0]](argv[1:])
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
