"""The shipped light weights and the record beside them agree (provenance, held-out set)."""

from __future__ import annotations

import json

import torch

from fapc.data.synthetic import scene_numbers
from fapc.eval import heldout as eval_heldout
from fapc.model import DEFAULT_WEIGHTS, ModelConfig, load_default_model

RECORD = DEFAULT_WEIGHTS.with_suffix(".json")


def test_record_describes_the_shipped_file():
    record = json.loads(RECORD.read_text())
    assert record["weights"] == DEFAULT_WEIGHTS.name
    model = load_default_model("cpu")
    assert model.config == ModelConfig.from_dict(record["model_config"])
    assert model.config == ModelConfig.preset(record["config"]["preset"], record["config"]["model"])
    blob = torch.load(DEFAULT_WEIGHTS, map_location="cpu", weights_only=True)
    assert blob["train_steps"] == record["selected"]["train_steps"]
    assert any(cmd.startswith("fapc train") for cmd in record["commands"])


def test_evaluations_default_scenes_are_held_out_of_the_recorded_training():
    trained = eval_heldout.training_seeds(DEFAULT_WEIGHTS)
    record = json.loads(RECORD.read_text())
    synth = [c for c in record["commands"] if c.startswith("fapc data synth")]
    assert synth, "the record must say how its training scenes were made"
    assert set(scene_numbers(40, 1)) <= trained  # the data behind the initial weights
    # the default of `fapc evaluate` (seed 10000, up to 20 scenes) never overlaps them
    assert eval_heldout.check_held_out(10_000, 20, DEFAULT_WEIGHTS) == len(trained)
    assert not trained & set(range(10_000, 10_020))
