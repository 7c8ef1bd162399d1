"""The openpi-compatible WebSocket: a client written to openpi-client's protocol (connect, read the metadata,
send packb(obs), read the reply) works unchanged; bad input gets the error map, auth takes openpi's scheme."""

from __future__ import annotations

import json

import httpx
import msgpack
import numpy as np
import pytest
from test_server_http import metric
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from client import wire
from client.protocol import prefix_rows
from devkit.server_harness import ServerThread
from devkit.servers import request_obs
from server.bundle import read_bundle
from server.config import Settings

# openpi-client opens the sync connection without a context manager, as this replica does
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")


def _pack_array(obj):  # openpi-client's msgpack_numpy.pack_array, as published
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _unpack_array(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


class OpenpiStyleClient:
    """openpi-client's WebsocketClientPolicy protocol: metadata on connect, infer = send packb(obs), recv."""

    def __init__(self, uri: str, api_key: str | None = None, scheme: str = "Api-Key"):
        headers = {"Authorization": f"{scheme} {api_key}"} if api_key else None
        self._packer = msgpack.Packer(default=_pack_array)
        self._ws = connect(uri, compression=None, max_size=None, additional_headers=headers)
        self.metadata = msgpack.unpackb(self._ws.recv(), object_hook=_unpack_array)

    def infer(self, obs: dict) -> dict:
        self._ws.send(self._packer.pack(obs))
        response = self._ws.recv()
        if isinstance(response, str):
            raise RuntimeError(f"Error in inference server:\n{response}")
        return msgpack.unpackb(response, object_hook=_unpack_array)

    def close(self):
        self._ws.close()


@pytest.fixture()
def bundle(models_dir):
    name = next(p for p in models_dir.iterdir()).name
    return read_bundle(next((models_dir / name).iterdir()))


def settings(models_dir, **kw) -> Settings:
    return Settings(models_dir=models_dir, max_queue_delay_ms=0.0, ort_intra_threads=1, log_level="warning", **kw)


def test_openpi_style_client_gets_metadata_and_the_http_chunk(models_dir, bundle):
    obs = request_obs(bundle, 3)
    with ServerThread(settings(models_dir)) as srv:
        ws_url = srv.url.replace("http://", "ws://")
        http = wire.unpackb(
            httpx.post(
                srv.url + "/v1/predict",
                content=wire.packb({"obs": obs, "seed": 5}),
                headers={"content-type": "application/msgpack"},
            ).content
        )
        for uri in (ws_url, f"{ws_url}/v1/models/{bundle.name}/ws"):
            c = OpenpiStyleClient(uri)
            try:
                assert c.metadata["name"] == bundle.name
                assert c.metadata["horizon"] == bundle.horizon and "obs_spec" in c.metadata
                bare = c.infer(obs)  # openpi-client sends the observation dict itself
                assert bare["actions"].shape == (bundle.horizon, bundle.action_dim)
                full = c.infer({"obs": obs, "seed": 5})  # or a full predict request
                np.testing.assert_array_equal(full["actions"], http["actions"])
                assert full["model"] == bundle.name and full["n_action_steps"] == bundle.n_action_steps
                prefix = np.full((2, bundle.action_dim), 0.25, np.float32)  # real-time chunking works here too
                inpainted = c.infer({"obs": obs, "seed": 5, "prefix_actions": prefix})
                assert inpainted["prefix_len"] == 2
                np.testing.assert_array_equal(inpainted["actions"][prefix_rows(bundle.n_obs_steps, 2)], prefix)
            finally:
                c.close()
        text = httpx.get(srv.url + "/metrics").text
    assert metric(text, "dpag_requests_total", transport="websocket", status="200") == 6


def test_bad_messages_get_the_error_map_and_the_connection_stays_usable(models_dir, bundle):
    with ServerThread(settings(models_dir)) as srv:
        c = OpenpiStyleClient(srv.url.replace("http://", "ws://"))
        try:
            for bad, code in (
                ({"x": np.zeros(2)}, "invalid_request"),
                ({"obs": request_obs(bundle), "seed": -1}, "invalid_request"),
                ({k: np.full_like(v, np.nan) for k, v in request_obs(bundle).items()}, "invalid_request"),
            ):
                with pytest.raises(RuntimeError) as e:
                    c.infer(bad)
                body = json.loads(str(e.value).split("\n", 1)[1])
                assert body["error"]["code"] == code and "Traceback" not in str(e.value)
            for frame, code in ((b"\xc1garbage", "bad_request"), ("text, not msgpack", "bad_request")):
                c._ws.send(frame)
                assert json.loads(c._ws.recv())["error"]["code"] == code
            assert c.infer(request_obs(bundle))["actions"].shape == (bundle.horizon, bundle.action_dim)
        finally:
            c.close()


@pytest.mark.parametrize("scheme", ["Api-Key", "Bearer"])
def test_api_key_in_openpi_or_bearer_scheme(models_dir, bundle, scheme):
    with ServerThread(settings(models_dir, api_key="s3cret")) as srv:
        uri = srv.url.replace("http://", "ws://")
        for key in (None, "wrong"):
            with pytest.raises(InvalidStatus) as e:
                OpenpiStyleClient(uri, key, scheme)
            assert e.value.response.status_code == 401
            assert json.loads(e.value.response.body)["error"]["code"] == "unauthorized"
        c = OpenpiStyleClient(uri, "s3cret", scheme)
        try:
            assert c.infer(request_obs(bundle))["actions"].shape == (bundle.horizon, bundle.action_dim)
        finally:
            c.close()


def test_unknown_model_is_refused_at_the_handshake(models_dir):
    with ServerThread(settings(models_dir)) as srv:
        with pytest.raises(InvalidStatus) as e:
            OpenpiStyleClient(srv.url.replace("http://", "ws://") + "/v1/models/nope/ws")
        assert e.value.response.status_code == 404
