"""Which forecaster produced an agent's modes in a cycle's result.

Shared by the core (which decides), the encoders (which write it into each marker's
text) and the client (which reads it back); no numpy, torch or ROS here.
"""

from __future__ import annotations

MODEL = "model"  # the network's forecast
CV = "cv"  # the cheap constant-velocity forecast of an agent the cycle had no room for
PREVIOUS = "prev"  # an agent the cycle had no room for: its recent model forecast, re-based to t0
KINDS = (MODEL, PREVIOUS, CV)

PRIORITY_EGO = "ego distance"  # over the cap: the agents nearest the ego are predicted by the model
PRIORITY_RECENT = "most recent"  # no ego known: the most recently seen
