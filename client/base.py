"""What every policy client shares: one ``predict`` shape (openpi-client's single ``infer``), typed info and
the context manager. A transport subclass implements ``_exchange``, ``info``, ``health`` and ``close``."""

from __future__ import annotations

import secrets
from typing import Any, TypeVar

import numpy as np

from . import jpeg
from .protocol import ModelInfo, accept_response, build_request

_Client = TypeVar("_Client", bound="BasePolicyClient")


class BasePolicyClient:
    model: str | None
    #: resend a request that got no answer (a replica died, a proxy failed) to another replica, unseen by the caller
    #: (``PolicyClient`` / ``ZenohPolicyClient`` ``failover=True``). The request carries a seed (drawn here when the
    #: caller gives none), so a resent request computes the same chunk, and the caller gets exactly one.
    failover: bool = False
    #: requests resent after a lost answer (failover only)
    resent = 0
    #: JPEG-encode image keys before sending (``client.jpeg``): a quality for every uint8 (T, H, W, 3) key, or per key
    jpeg_quality: int | dict[str, int] | None = None

    def predict(self, obs: dict, **fields: Any) -> np.ndarray:
        """Send one observation (``{key: (n_obs_steps, *shape)}``), return the action chunk (float32).

        ``fields``: the request's optional fields, as :func:`client.protocol.build_request` takes them (``seed``,
        ``num_inference_steps``, ``obs_timestamp``, ``request_id``, ``prefix_actions``: actions the robot will
        still execute, which the answer continues)."""
        if self.failover and fields.get("seed") is None:
            fields["seed"] = secrets.randbits(63)
        req = build_request(obs if self.jpeg_quality is None else jpeg.compress(obs, self.jpeg_quality), **fields)
        reply, rtt = self._exchange(req)
        return accept_response(self, reply, req, rtt)

    def _exchange(self, request: dict) -> tuple[Any, float]:
        """Put the request map on the wire; return the decoded response map and the round trip in seconds,
        or raise the typed error of ``client.errors``."""
        raise NotImplementedError

    def info(self) -> dict:
        raise NotImplementedError

    def model_info(self) -> ModelInfo:
        """``info()`` as a typed :class:`~client.protocol.ModelInfo` (the default model when none was named)."""
        return ModelInfo.from_info(self.info(), self.model)

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self: _Client) -> _Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
