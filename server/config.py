"""Server settings from ``DPAG_*`` environment variables (DESIGN.md §10), each with a safe default.

``Settings.from_env()`` raises ``ValueError`` naming the variable when a value cannot be used, so a
misconfigured server refuses to start instead of running with a surprise.
"""

from __future__ import annotations

import os
import socket
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from client.protocol import DEFAULT_ZENOH_PREFIX

DEFAULT_MODELS_DIR = Path(__file__).resolve().parent / "default_models"
#: the model the embedded models dir serves on /v1/predict (its others are served by name)
EMBEDDED_DEFAULT_MODEL = "peg_in_hole"


#: the runtimes a bundle can run on (server.runtime.make_policy)
RUNTIMES = ("onnxruntime", "cuda", "openvino")


@dataclass(frozen=True)
class Settings:
    models_dir: Path = DEFAULT_MODELS_DIR
    # None: EMBEDDED_DEFAULT_MODEL from the embedded models dir, else the first served model by name
    default_model: str | None = None
    host: str = "127.0.0.1"  # used by `python -m server`; with `uvicorn server.app:app` uvicorn's --host decides
    port: int = 8000
    api_key: str | None = None
    admin_key: str | None = None
    max_body_bytes: int = 8 * 1024 * 1024
    max_arrays: int = 64
    max_array_bytes: int = 8 * 1024 * 1024
    max_batch_size: int = 16
    max_queue_delay_ms: float = 2.0
    queue_capacity: int = 64
    # requests carrying JPEG frames are decoded and validated on these threads, off the event loop and off Zenoh's
    # callback threads; at most decode_queue in the pool (running or waiting), beyond that a 503 with Retry-After
    # (server.decode_pool)
    decode_workers: int = 2
    decode_queue: int = 16
    request_timeout_ms: float = 10_000.0
    drain_timeout_s: float = 2.0
    ort_intra_threads: int | None = None  # None: half the cores, 1..4
    ort_inter_threads: int = 1
    runtime: str = "onnxruntime"  # or "cuda" (pip install 'dpag[cuda]'), "openvino" (pip install 'dpag[openvino]')
    inference_precision: str | None = None  # OpenVINO only: "bf16" on CPUs with AMX / AVX512-BF16 (opt-in)
    zenoh: bool = False
    zenoh_config: Path | None = None
    # serve Zenoh on an endpoint other hosts reach without authenticating them (server.zenoh_config.refusal)
    zenoh_allow_unauthenticated: bool = False
    zenoh_prefix: str = DEFAULT_ZENOH_PREFIX
    server_id: str = field(default_factory=lambda: f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}")
    log_level: str = "info"

    def __post_init__(self) -> None:
        if self.default_model is None and Path(self.models_dir).resolve() == DEFAULT_MODELS_DIR:
            object.__setattr__(self, "default_model", EMBEDDED_DEFAULT_MODEL)

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> Settings:
        env = os.environ if env is None else env
        kw: dict = {}

        def get(name: str) -> str | None:
            v = env.get(f"DPAG_{name}")
            return None if v is None or v.strip() == "" else v.strip()

        def num(name: str, typ: type[int] | type[float], lo: float, attr: str) -> None:
            v = get(name)
            if v is None:
                return
            try:
                x = typ(v)
            except ValueError:
                raise ValueError(f"DPAG_{name}={v!r} is not a valid {typ.__name__}") from None
            if x < lo:
                raise ValueError(f"DPAG_{name}={v!r} must be >= {lo}")
            kw[attr] = x

        if (v := get("MODELS_DIR")) is not None:
            kw["models_dir"] = Path(v).expanduser()
        if (v := get("DEFAULT_MODEL")) is not None:
            kw["default_model"] = v
        if (v := get("HOST")) is not None:
            kw["host"] = v
        num("PORT", int, 0, "port")
        for name, attr in (("API_KEY", "api_key"), ("ADMIN_KEY", "admin_key")):
            if (v := env.get(f"DPAG_{name}")) is not None and v != "":
                kw[attr] = v
        num("MAX_BODY_BYTES", int, 1024, "max_body_bytes")
        num("MAX_ARRAYS", int, 1, "max_arrays")
        num("MAX_ARRAY_BYTES", int, 1, "max_array_bytes")
        num("MAX_BATCH_SIZE", int, 1, "max_batch_size")
        num("MAX_QUEUE_DELAY_MS", float, 0.0, "max_queue_delay_ms")
        num("QUEUE_CAPACITY", int, 1, "queue_capacity")
        num("DECODE_WORKERS", int, 1, "decode_workers")
        num("DECODE_QUEUE", int, 1, "decode_queue")
        num("REQUEST_TIMEOUT_MS", float, 1.0, "request_timeout_ms")
        num("DRAIN_TIMEOUT_S", float, 0.0, "drain_timeout_s")
        num("ORT_INTRA_THREADS", int, 1, "ort_intra_threads")
        num("ORT_INTER_THREADS", int, 1, "ort_inter_threads")
        if (v := get("RUNTIME")) is not None:
            if v not in RUNTIMES:
                raise ValueError(f"DPAG_RUNTIME={v!r} must be one of {', '.join(RUNTIMES)}")
            kw["runtime"] = v
        if (v := get("INFERENCE_PRECISION")) is not None:
            if v not in ("bf16", "f32"):
                raise ValueError(f"DPAG_INFERENCE_PRECISION={v!r} must be bf16 or f32 (OpenVINO's hint)")
            kw["inference_precision"] = v

        def flag(name: str, attr: str) -> None:
            v = get(name)
            if v is None:
                return
            if v.lower() not in ("0", "1", "true", "false", "yes", "no", "on", "off"):
                raise ValueError(f"DPAG_{name}={v!r} must be 0/1/true/false/yes/no/on/off")
            kw[attr] = v.lower() in ("1", "true", "yes", "on")

        flag("ZENOH", "zenoh")
        flag("ZENOH_ALLOW_UNAUTHENTICATED", "zenoh_allow_unauthenticated")
        if (v := get("ZENOH_CONFIG")) is not None:
            p = Path(v).expanduser()
            if not p.is_file():
                raise ValueError(f"DPAG_ZENOH_CONFIG={v!r}: no such file")
            kw["zenoh_config"] = p
        if (v := get("ZENOH_PREFIX")) is not None:
            v = v.strip("/")
            if not v or any(c in v for c in "*$?#"):
                raise ValueError(f"DPAG_ZENOH_PREFIX={v!r} must be a plain key expression without wildcards")
            kw["zenoh_prefix"] = v
        if (v := get("SERVER_ID")) is not None:
            if "/" in v or any(c in v for c in "*$?#"):
                raise ValueError(f"DPAG_SERVER_ID={v!r} must be a single key-expression chunk")
            kw["server_id"] = v
        if (v := get("LOG_LEVEL")) is not None:
            if v.lower() not in ("debug", "info", "warning", "error", "critical"):
                raise ValueError(f"DPAG_LOG_LEVEL={v!r} must be debug, info, warning, error or critical")
            kw["log_level"] = v.lower()
        return cls(**kw)
