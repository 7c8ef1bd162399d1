"""The robot-facing contract shared by every loop, client and the server (DESIGN.md §4).

Chunk rows. A predicted chunk has ``horizon`` rows; row ``n_obs_steps - 1`` is the action for the newest
observation (Diffusion Policy's convention: training windows start ``n_obs_steps - 1`` ticks before it).
A controller executes rows ``n_obs_steps - 1 ... n_obs_steps - 2 + n_action_steps``, shifted by the ticks
that passed since the observation. :func:`executed_rows` is that rule; the synchronous evaluation loop
(``sim_robot.rollout.run_episode``) and the wall-clock ``ActionChunker`` both call it.

Prefix rows (real-time chunking). A request's ``prefix_actions`` (d, action_dim) are the actions the robot will
still execute before the new chunk takes over; the answer's rows ``n_obs_steps - 1 ... n_obs_steps - 2 + d``
(:func:`prefix_rows`, the first d executed rows) equal them exactly, and the rows after continue them.

Requests and responses. :func:`build_request` makes the predict map of DESIGN.md §4 and
:func:`accept_response` checks a reply; every client (HTTP, Zenoh) uses both.

Model info. :class:`ModelInfo` (with an :class:`ObsSpec` per observation key) is what a robot reads from a model's
info map (``GET /v1/models/{name}``, Zenoh ``<prefix>/models/<name>/info``); both clients' ``model_info()``
return it.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import PolicyServerError, error_from_body
from .stats import Timing

__all__ = [
    "DEFAULT_ZENOH_ENDPOINT",
    "DEFAULT_ZENOH_PREFIX",
    "MAX_REQUEST_ID",
    "MSGPACK",
    "REQUEST_FIELDS",
    "RESPONSE_FIELDS",
    "Field",
    "TIMEOUT_HEADER",
    "ModelInfo",
    "ObsSpec",
    "accept_response",
    "build_request",
    "executed_rows",
    "is_frame_stack",
    "rows_from_newest",
    "check_n_action_steps",
    "prefix_rows",
    "zenoh_actions_key",
    "zenoh_info_key",
    "zenoh_obs_key",
    "zenoh_predict_key",
    "zenoh_replica_predict_key",
    "zenoh_server_token",
]

#: Zenoh key-expression prefix of every key (DESIGN.md §6) and the server's built-in loopback endpoint
DEFAULT_ZENOH_PREFIX = "dpag"
DEFAULT_ZENOH_ENDPOINT = "tcp/127.0.0.1:7447"


def zenoh_predict_key(prefix: str, model: str) -> str:
    """The queryable that answers predict requests for ``model`` (DESIGN.md §6)."""
    return f"{prefix}/models/{model}/predict"


def zenoh_info_key(prefix: str, model: str) -> str:
    """The queryable that answers with ``model``'s info map, the same as ``GET /v1/models/{name}``."""
    return f"{prefix}/models/{model}/info"


def zenoh_obs_key(prefix: str, robot_id: str) -> str:
    """Where a streaming robot publishes its requests (``robot_id`` "*": the server's subscription)."""
    return f"{prefix}/robots/{robot_id}/obs"


def zenoh_actions_key(prefix: str, robot_id: str) -> str:
    """Where the server publishes the answers to ``robot_id``'s streamed requests."""
    return f"{prefix}/robots/{robot_id}/actions"


def zenoh_replica_predict_key(prefix: str, server_id: str, model: str) -> str:
    """One replica's own predict queryable for ``model``, beside the shared one: a failover client picks the
    replica (from the liveliness tokens) and spreads its queries over them (DESIGN.md §6)."""
    return f"{prefix}/replicas/{server_id}/models/{model}/predict"


def zenoh_server_token(prefix: str, server_id: str) -> str:
    """A server replica's liveliness token (``server_id`` "*": every replica)."""
    return f"{prefix}/servers/{server_id}"


#: HTTP: the codec's content type, and the header carrying the time a client will still wait (DESIGN.md §5)
MSGPACK = "application/msgpack"
TIMEOUT_HEADER = "X-DPAG-Timeout-Ms"


def executed_rows(actions: np.ndarray, n_obs_steps: int, n_action_steps: int) -> np.ndarray:
    """The ``n_action_steps`` rows of a ``(horizon, action_dim)`` chunk that run, oldest first.

    Raises ValueError when the chunk is too short to hold them.
    """
    a = np.asarray(actions)
    first = n_obs_steps - 1
    if n_obs_steps < 1 or n_action_steps < 1:
        raise ValueError(f"n_obs_steps and n_action_steps must be >= 1, got {n_obs_steps}, {n_action_steps}")
    if a.ndim != 2 or a.shape[0] < first + n_action_steps:
        raise ValueError(
            f"a chunk of shape {a.shape} cannot hold rows {first}..{first + n_action_steps - 1} "
            f"(n_obs_steps={n_obs_steps}, n_action_steps={n_action_steps})"
        )
    return a[first : first + n_action_steps]


def is_frame_stack(a: np.ndarray) -> bool:
    """Whether an observation stack (steps first) holds camera frames: uint8 (T, H, W, 3) (DESIGN.md §2)."""
    return a.dtype == np.uint8 and a.ndim == 4 and a.shape[-1] == 3


MAX_REQUEST_ID = 128  # characters of a request_id (printable); the server refuses a longer one with a 422


@dataclass(frozen=True)
class Field:
    """One field of the predict request or response (DESIGN.md §4): the server's checks, its OpenAPI document
    (``server.openapi``) and the clients' ``build_request`` and ``accept_response`` follow these tables."""

    name: str
    kind: str  # "array map" (key -> array), "array", "string", "number", "integer" or "object"
    description: str
    required: bool = False
    minimum: int | None = None
    max_length: int | None = None


REQUEST_FIELDS = (
    Field("obs", "array map", "observation key -> array (n_obs_steps, *shape) in the spec's dtype", required=True),
    Field("request_id", "string", "1-128 printable characters, echoed in the response", max_length=MAX_REQUEST_ID),
    Field("obs_timestamp", "number", "echoed in the response"),
    Field("seed", "integer", "same seed, same chunk, whatever the batch", minimum=0),
    Field(
        "num_inference_steps",
        "integer",
        "DDIM steps; = num_train_timesteps is DDPM; at most inference.max_steps",
        minimum=1,
    ),
    Field(
        "prefix_actions",
        "array",
        "float (d, action_dim), env units, 0 <= d <= horizon - n_obs_steps + 1: actions the robot will still "
        "execute; the answer's rows n_obs_steps-1 ... n_obs_steps-2+d equal them and the rest continue them "
        "(real-time chunking)",
    ),
)
RESPONSE_FIELDS = (
    Field("actions", "array", "float32 (horizon, action_dim), env units", required=True),
    Field("n_action_steps", "integer", "the rows a controller executes per chunk", required=True),
    Field("model", "string", "the model's name", required=True),
    Field("version", "string", "the model's version", required=True),
    Field("request_id", "string", "the request's, or one the server made", required=True),
    Field("obs_timestamp", "number", "the request's, when it sent one"),
    Field("prefix_len", "integer", "d of the request's prefix_actions (only when sent)"),
    Field("timing", "object", "queue_ms, inference_ms and server_ms, the server's own", required=True),
)


def rows_from_newest(horizon: int, n_obs_steps: int) -> int:
    """The rows of a chunk from the newest observation's (row ``n_obs_steps - 1``) to the last: the most rows a
    controller can run per chunk (``n_action_steps``) and the longest ``prefix_actions``."""
    return horizon - n_obs_steps + 1


def check_n_action_steps(n_action_steps: int, horizon: int, n_obs_steps: int, what: str = "n_action_steps") -> None:
    """ValueError unless ``1 <= n_action_steps <= rows_from_newest(horizon, n_obs_steps)``; ``what`` names it."""
    top = rows_from_newest(horizon, n_obs_steps)
    if not 1 <= n_action_steps <= top:
        raise ValueError(f"{what} {n_action_steps} must be in [1, horizon - n_obs_steps + 1] = [1, {top}]")


def prefix_rows(n_obs_steps: int, d: int) -> slice:
    """The rows of a chunk that a d-row prefix fixes: the first d of the rows that run."""
    first = n_obs_steps - 1
    return slice(first, first + d)


def build_request(
    obs: dict,
    *,
    seed: int | None = None,
    num_inference_steps: int | None = None,
    obs_timestamp: float | None = None,
    request_id: str | None = None,
    prefix_actions: np.ndarray | None = None,
) -> dict:
    """The predict request map of DESIGN.md §4."""
    if not isinstance(obs, dict) or not obs:
        raise TypeError(f"obs must be a non-empty dict {{key: array (n_obs_steps, *shape)}}, got {type(obs).__name__}")
    req: dict[str, Any] = {
        # a map (JPEG frames, client.jpeg) goes as it is; anything else as a C-order array
        "obs": {str(k): v if isinstance(v, dict) else np.ascontiguousarray(v) for k, v in obs.items()},
        "request_id": request_id or uuid.uuid4().hex,
    }
    if seed is not None:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        req["seed"] = int(seed)
    if num_inference_steps is not None:
        if (
            isinstance(num_inference_steps, bool)
            or not isinstance(num_inference_steps, (int, np.integer))
            or num_inference_steps < 1
        ):
            raise ValueError(f"num_inference_steps must be an int >= 1, got {num_inference_steps!r}")
        req["num_inference_steps"] = int(num_inference_steps)
    if obs_timestamp is not None:
        req["obs_timestamp"] = float(obs_timestamp)
    if prefix_actions is not None:
        prefix = np.ascontiguousarray(prefix_actions, dtype=np.float32)
        if prefix.ndim != 2:
            raise ValueError(f"prefix_actions must be (d, action_dim), got shape {prefix.shape}")
        req["prefix_actions"] = prefix
    return req


def accept_response(client: Any, reply: Any, request: dict, rtt: float) -> np.ndarray:
    """Validate a predict response to ``request``, record it on ``client`` (last_response, last_timing, stats)
    and return its actions."""
    if not isinstance(reply, dict):
        raise PolicyServerError(f"predict reply is a {type(reply).__name__}, not a map", code="bad_response")
    if "error" in reply:
        raise error_from_body(None, reply)
    actions = reply.get("actions")
    if isinstance(actions, list):
        actions = np.asarray(actions, dtype=np.float32)
    if not isinstance(actions, np.ndarray) or actions.ndim != 2:
        raise PolicyServerError(
            f"predict reply has no (horizon, action_dim) 'actions' array "
            f"(got {type(actions).__name__} {getattr(actions, 'shape', '')})",
            code="bad_response",
        )
    if actions.dtype.kind != "f" or not np.isfinite(actions).all():
        raise PolicyServerError(
            f"predict reply carries non-finite or non-float actions (dtype {actions.dtype}); "
            "refusing to hand them to the robot",
            code="non_finite_actions",
        )
    rid, sent = reply.get("request_id"), request.get("request_id")
    if sent is not None and rid is not None and rid != sent:
        raise PolicyServerError(f"reply is for request {rid!r}, sent {sent!r}", code="bad_response")
    if "prefix_actions" in request and reply.get("prefix_len") != len(request["prefix_actions"]):
        raise PolicyServerError(
            f"sent a {len(request['prefix_actions'])}-row prefix, the reply says prefix_len "
            f"{reply.get('prefix_len')!r}: the server did not inpaint it",
            code="bad_response",
        )
    client.last_response = reply
    client.last_timing = Timing.from_reply(rtt, reply.get("timing"))
    client.stats.record(client.last_timing)
    return actions


@dataclass(frozen=True)
class ObsSpec:
    """One observation key: per-step ``shape``, ``dtype`` ("float32" | "uint8") and whether it is an image."""

    shape: tuple[int, ...]
    dtype: str
    image: bool = False

    @classmethod
    def from_json(cls, d: dict) -> ObsSpec:
        """From an obs_spec entry of model.json / the info map: ``{"shape": [...], "dtype": ..., "image": ...}``."""
        return cls(tuple(int(n) for n in d["shape"]), str(d["dtype"]), bool(d.get("image", False)))

    def to_json(self) -> dict:
        return {"shape": list(self.shape), "dtype": self.dtype, "image": self.image}


@dataclass(frozen=True)
class ModelInfo:
    """The fields of a model's info map that a robot loop needs."""

    name: str
    version: str
    obs_spec: dict[str, ObsSpec]
    n_obs_steps: int
    n_action_steps: int
    horizon: int
    action_dim: int

    @classmethod
    def from_info(cls, info: dict, model: str | None = None) -> ModelInfo:
        """From one model's info map, or from the listing (``GET /v1/models``): the entry named ``model``, else
        the default model, else the first. ValueError naming what is missing."""
        m = info
        if "models" in info:
            models = info["models"]
            if not models:
                raise ValueError("the server serves no model")
            if model is not None:
                matches = [x for x in models if x.get("name") == model]
                if not matches:
                    served = sorted(str(x.get("name")) for x in models)
                    raise ValueError(f"the server does not serve model {model!r}; it serves {served}")
                m = matches[0]
            else:
                default = info.get("default_model")
                m = next((x for x in models if x.get("name") == default), models[0])
        try:
            return cls(
                name=str(m["name"]),
                version=str(m["version"]),
                obs_spec={k: ObsSpec.from_json(v) for k, v in m["obs_spec"].items()},
                n_obs_steps=int(m["n_obs_steps"]),
                n_action_steps=int(m["n_action_steps"]),
                horizon=int(m["horizon"]),
                action_dim=int(m["action_dim"]),
            )
        except KeyError as e:
            raise ValueError(f"the model's info lacks {e.args[0]!r}: it has {sorted(m)}") from None
