"""LeRobot's own normaliser files for the pi0.5 test (crates/pi05/tests/norm.rs).

Run in a throwaway environment with LeRobot (not CI):

    python3 -m venv /tmp/lrenv && /tmp/lrenv/bin/pip install "lerobot==0.4.4"
    /tmp/lrenv/bin/python scripts/pi05_lerobot_norm_golden.py crates/pi05/tests/data/lerobot-norm

It saves a policy_preprocessor / policy_postprocessor pipeline with
LeRobot's NormalizerProcessorStep / UnnormalizerProcessorStep in QUANTILES
mode for state and action (pi0.5's mapping), with hand-chosen statistics
(one action dimension has q01 == q99, where LeRobot's eps applies), and
golden.json: one state and one action and what LeRobot's step made of them.
"""
import json, sys
import numpy as np
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.processor import DataProcessorPipeline
from lerobot.processor.normalize_processor import NormalizerProcessorStep, UnnormalizerProcessorStep
out = sys.argv[1]
features = {
    "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(3,)),
    "action": PolicyFeature(type=FeatureType.ACTION, shape=(2,)),
}
norm_map = {FeatureType.STATE: NormalizationMode.QUANTILES, FeatureType.ACTION: NormalizationMode.QUANTILES,
            FeatureType.VISUAL: NormalizationMode.IDENTITY}
stats = {
    "observation.state": {"mean": [0.1, -0.2, 0.3], "std": [1.0, 2.0, 0.5], "q01": [-1.0, -2.0, 0.0], "q99": [1.0, 2.0, 0.6],
                          "min": [-1.5, -3, -0.1], "max": [1.5, 3, 0.7]},
    "action": {"mean": [0.0, 0.5], "std": [0.25, 0.1], "q01": [-0.5, 0.5], "q99": [0.5, 0.5],
               "min": [-0.6, 0.5], "max": [0.6, 0.5]},
}
pre = DataProcessorPipeline(steps=[NormalizerProcessorStep(features=features, norm_map=norm_map, stats=stats)], name="policy_preprocessor")
pre.save_pretrained(out)
post = DataProcessorPipeline(steps=[UnnormalizerProcessorStep(features={"action": features["action"]}, norm_map=norm_map, stats=stats)], name="policy_postprocessor")
post.save_pretrained(out)
import torch
step = pre.steps[0]
x = torch.tensor([[0.5, 1.0, 0.3]])
a = torch.tensor([[0.25, 0.5]])
from lerobot.processor.core import TransitionKey
from lerobot.processor.converters import create_transition
t = create_transition(observation={"observation.state": x}, action=a)
n = step(t)
golden = {"state_in": x[0].tolist(), "state_norm": n[TransitionKey.OBSERVATION]["observation.state"][0].tolist(),
          "action_in": a[0].tolist(), "action_norm": n[TransitionKey.ACTION][0].tolist()}
json.dump(golden, open(f"{out}/golden.json", "w"), indent=1)
print(golden)
