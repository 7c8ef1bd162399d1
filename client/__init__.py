"""What a robot controller imports: a policy client and a control loop helper that never stalls.

    from client import PolicyClient, ActionChunker
    policy = PolicyClient("http://127.0.0.1:8000", model="pusht")
    chunker = ActionChunker(policy, n_action_steps=8, control_hz=10, n_obs_steps=2)
    action = chunker.act(obs)          # once per control tick

Depends on numpy and msgpack only; ``ZenohPolicyClient`` imports zenoh when it is created
(``pip install dpag[zenoh]``).
"""

__version__ = "0.2.0"

from .chunker import ActionChunker, ModelChanged, TickInfo
from .errors import PolicyError, PolicyRejected, PolicyServerError, PolicyTimeout, PolicyUnavailable
from .http_client import PolicyClient
from .stats import LatencyStats, Timing
from .zenoh_client import ZenohPolicyClient

__all__ = [
    "ActionChunker",
    "LatencyStats",
    "ModelChanged",
    "PolicyClient",
    "PolicyError",
    "PolicyRejected",
    "PolicyServerError",
    "PolicyTimeout",
    "PolicyUnavailable",
    "TickInfo",
    "Timing",
    "ZenohPolicyClient",
]
