"""Stand-in for lerobot.teleoperators.utils (lerobot 0.4.4)."""

from enum import Enum


class TeleopEvents(str, Enum):
    SUCCESS = "success"
    FAILURE = "failure"
    RERECORD_EPISODE = "rerecord_episode"
    IS_INTERVENTION = "is_intervention"
    TERMINATE_EPISODE = "terminate_episode"
