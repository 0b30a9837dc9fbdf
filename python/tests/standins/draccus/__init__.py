"""Stand-in for draccus (see ../README.md)."""

import json
from types import SimpleNamespace


# Fields that LeRobot's config dataclasses type as dicts, not nested configs.
DICT_FIELDS = {"end_effector_step_sizes", "end_effector_bounds", "crop_params_dict"}


def _ns(x):
    if isinstance(x, dict):
        return SimpleNamespace(**{k: v if k in DICT_FIELDS else _ns(v) for k, v in x.items()})
    return x


def parse(config_class, config_path=None, args=None):
    with open(config_path) as f:
        return _ns(json.load(f))
