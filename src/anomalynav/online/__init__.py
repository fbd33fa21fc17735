"""Learning while walking: score a stream of frames and adapt the model from the robot's
own footholds as they come (``OnlineLearner``; the ``anomalynav online`` stage,
``online_sortie``). See docs/online.md."""

from anomalynav.online.learner import (
    ONLINE_METHODS,
    OnlineLearner,
    OnlineSettings,
    Update,
    check_online_model,
)
from anomalynav.online.stream import StreamedFrame, online_sortie, stream_sortie

__all__ = ["ONLINE_METHODS", "OnlineLearner", "OnlineSettings", "StreamedFrame", "Update",
           "check_online_model", "online_sortie", "stream_sortie"]
