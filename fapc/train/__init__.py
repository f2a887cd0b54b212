"""``fapc train``: train the networks on sequences of consecutive frames (paper section 3.3).

Each weight update sees ``scenes_per_batch`` scans x ``frames_per_sequence`` consecutive
frames; every scan keeps its own map from frame to frame (stored features detached),
the losses of the whole sequence are accumulated and the weights updated after it
(the paper: 8 scenes x 8 frames). The run folder records every setting in
``config.yaml`` and holds ``checkpoint.pt`` (``--resume``), ``best.pt``, ``final.pt``
and ``log.jsonl``.

- :mod:`fapc.train.config`: the settings (:class:`TrainConfig`), recorded and resumed
- :mod:`fapc.train.cli`: the command (``--config``, ``--set``, flags, ``--resume``)
- :mod:`fapc.train.trainer`: the training loop (:class:`~fapc.train.trainer.Trainer`)
- :mod:`fapc.train.data`: the scans it trains on, their sequences and augmentation
- :mod:`fapc.train.run_folder`: the files of a run folder
"""

from fapc.train.cli import add_arguments, config_from_args, given_settings, run, run_config
from fapc.train.config import (
    NEIGHBOURHOODS,
    PIXEL_SAMPLINGS,
    PRESETS,
    AugmentConfig,
    DataConfig,
    ScheduleConfig,
    TrainConfig,
    ValConfig,
    absolute_paths,
    config_from_dict,
    trained_in,
)

__all__ = [
    "NEIGHBOURHOODS", "PIXEL_SAMPLINGS", "PRESETS", "AugmentConfig", "DataConfig",
    "ScheduleConfig", "TrainConfig", "ValConfig", "absolute_paths", "add_arguments",
    "config_from_args", "config_from_dict", "given_settings", "run", "run_config",
    "trained_in",
]
