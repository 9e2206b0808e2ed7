"""Evaluation of AirCode object descriptors against baselines, paper-style.

* ``datasets``: readers for MOT gt.txt, DAVIS-2016, OTB groundtruth_rect.txt, KITTI
  tracking label_02, ScanNet sample pairs, PhotoTourism samples.
* ``metrics``: precision / recall / F1 at a threshold, PR curve, average precision,
  recall@k.
* ``baselines``: mean-pooled RootSIFT and VLAD (numpy k-means codebook).
* ``harness``: cached key-points, server-identical object key-point sets, methods.
* ``protocol``: object matching over frame gaps d, relocalization recall@k.
* ``calibration``: F1-maximising thresholds on warped validation views.
* ``run``: ``eval_main(argv)`` behind ``aircode-db eval``; ``plots``: tables and figure.

Nothing is imported here, so ``metrics`` / ``datasets`` / ``baselines`` stay torch-free;
import ``aircode_server.evaluation.run.eval_main`` for the CLI.
"""
