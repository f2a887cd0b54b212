"""``fapc evaluate`` and ``fapc calibrate``: a model scored on held-out scans as the paper
measures it (2D online and final, 3D, accuracy by number of fusions, ablations, weights
against weights), its confidence calibrated, a recorded sequence checked from geometry.

- :mod:`fapc.eval.evaluate`: the measuring loop (what each figure is: its docstring)
- :mod:`fapc.eval.scans`: the scans it scores; :mod:`fapc.eval.heldout`: that none was
  trained on; :mod:`fapc.eval.worlds`: the same scans in other world frames
- :mod:`fapc.eval.scoring`: per-frame and per-point scoring pieces
- :mod:`fapc.eval.parallel`: scans scored in worker processes
- :mod:`fapc.eval.report`, :mod:`fapc.eval.plot`, :mod:`fapc.eval.reliability`: the JSON,
  the tables and the pictures
- :mod:`fapc.eval.calibration`: reliability, ECE and temperature scaling (numpy);
  :mod:`fapc.eval.calibrate`: the ``fapc calibrate`` command
- :mod:`fapc.eval.geometry`: ``fapc evaluate --geometry``
- :mod:`fapc.eval.cli`: the ``fapc evaluate`` command
"""

from fapc.eval.evaluate import (
    ABLATIONS,
    BASELINE,
    FULL,
    TRAINED_ABLATIONS,
    EvalConfig,
    ScanResult,
    Variant,
    WeightFiles,
    ablation_key,
    evaluate,
    evaluate_models,
    evaluate_scan,
    load_model,
    neighbourhood_sweep,
    score_scan,
    segmenter_config,
    variant_model,
    with_neighbours,
    world_variants,
)

__all__ = [
    "ABLATIONS", "BASELINE", "FULL", "TRAINED_ABLATIONS", "EvalConfig", "ScanResult",
    "Variant", "WeightFiles", "ablation_key", "evaluate", "evaluate_models", "evaluate_scan",
    "load_model", "neighbourhood_sweep", "score_scan", "segmenter_config", "variant_model",
    "with_neighbours", "world_variants",
]
