"""The model bundle format (DESIGN.md §3): the ONLY reader and writer of it (``server.runtime`` runs one).

A bundle is a directory ``<models_dir>/<name>/<version>/`` holding ``model.json`` (format_version 1, the
fields of the team conventions) and the ONNX graphs ``obs_encoder.onnx`` and ``noise_pred.onnx`` plus any
external-data files, every one of them listed with its sha256 under ``model.json["files"]``.

Producers (``training.export``, the tests' hand-built bundle) fill a :class:`BundleMeta`; :func:`validate_meta` is
the single check of a model.json, run when a bundle is written and when it is read. Importable with numpy only;
no web stack, no torch.
"""

from __future__ import annotations

import datetime as _dt
import functools
import hashlib
import json
import math
import os
import re
import shutil
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from client.protocol import ObsSpec, check_n_action_steps
from server.sampler import Consistency, Progressive, Student

FORMAT_VERSION = 1
MODEL_JSON = "model.json"
OBS_ENCODER = "obs_encoder.onnx"
NOISE_PRED = "noise_pred.onnx"
OBS_DTYPES = ("float32", "uint8")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,127}$")
_SHA_RE = re.compile(r"^[0-9a-f]{64}$")
# ddpm: DDPM at K steps, DDIM below; consistency and progressive: distilled students (server.sampler.Student)
SCHEDULER_TYPES = ("ddpm", "consistency", "progressive")


class BundleError(ValueError):
    """A bundle that cannot be served; the message names the bundle and what is wrong."""


def sha256_file(path: os.PathLike | str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# --------------------------------------------------------------------------------------------- validation


def _field(d: Mapping, key: str, where: str) -> Any:
    if not isinstance(d, Mapping):
        raise BundleError(f"{where} must be an object, got {type(d).__name__}")
    if key not in d:
        raise BundleError(f"missing field {where}.{key}" if where != "model.json" else f"missing field {key!r}")
    return d[key]


def _int(d: Mapping, key: str, where: str, lo: int = 1) -> int:
    v = _field(d, key, where)
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise BundleError(f"field {where}.{key} must be an integer >= {lo}, got {v!r}")
    return v


def _str(d: Mapping, key: str, where: str) -> str:
    v = _field(d, key, where)
    if not isinstance(v, str) or not v:
        raise BundleError(f"field {where}.{key} must be a non-empty string, got {v!r}")
    return v


def _floats(v: Any, n: int, what: str, nonzero: bool = False) -> list[float]:
    if (
        not isinstance(v, list)
        or len(v) != n
        or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
    ):
        raise BundleError(f"{what} must be a list of {n} finite numbers, got {v!r:.120}")
    if nonzero and any(x == 0 for x in v):
        raise BundleError(f"{what} must not contain 0")
    return [float(x) for x in v]


@dataclass(frozen=True)
class BundleMeta:
    """What a producer says about a bundle; :meth:`to_json` adds the format's constants (format_version, the
    DDPM scheduler type, beta schedule and epsilon prediction) and gives model.json's map, less ``created`` and
    ``files``, which :func:`write_bundle` fills in."""

    name: str
    version: str
    algo: str  # "dp" | "dpag"
    obs_spec: Mapping[str, ObsSpec]
    action_dim: int
    horizon: int
    n_obs_steps: int
    n_action_steps: int
    num_train_timesteps: int
    default_steps: int
    max_steps: int
    # {"action": {"scale", "offset"}, "obs": {low-dim key: {"scale", "offset"}}, and optionally
    # "action_relative": {"to": low-dim key, "scale", "offset": horizon * action_dim, row-major}}
    normalizer: Mapping[str, Any]
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    training: Mapping[str, Any] = field(default_factory=dict)  # free-form summary: task, epochs, losses, ...
    student: Student | None = None  # a distilled student's sampler (training.distill)

    def scheduler_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "type": scheduler_type(self.student),
            "num_train_timesteps": self.num_train_timesteps,
            "beta_schedule": "squaredcos_cap_v2",
            "prediction_type": "epsilon",
            "clip_sample": self.clip_sample,
            "clip_sample_range": self.clip_sample_range,
        }
        if self.student is not None:
            out["timesteps"] = list(self.student.timesteps)
        if isinstance(self.student, Consistency):
            out["sigma_data"] = self.student.sigma_data
            out["timestep_scaling"] = self.student.timestep_scaling
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "format_version": FORMAT_VERSION,
            "name": self.name,
            "version": self.version,
            "algo": self.algo,
            "obs_spec": {k: s.to_json() for k, s in self.obs_spec.items()},
            "action_dim": self.action_dim,
            "horizon": self.horizon,
            "n_obs_steps": self.n_obs_steps,
            "n_action_steps": self.n_action_steps,
            "scheduler": self.scheduler_json(),
            "inference": {"default_steps": self.default_steps, "max_steps": self.max_steps},
            "normalizer": json.loads(json.dumps(self.normalizer)),
            "training": json.loads(json.dumps(self.training)),
        }


def scheduler_type(student: Student | None) -> str:
    """model.json's scheduler.type for a policy's sampler."""
    if student is None:
        return "ddpm"
    return "consistency" if isinstance(student, Consistency) else "progressive"


def scheduler_student(sch: Mapping) -> Student | None:
    """The distilled student's sampler a model.json scheduler section describes (None for type ddpm)."""
    kind = sch.get("type")
    if kind not in ("consistency", "progressive"):
        return None
    grid = _field(sch, "timesteps", "scheduler")
    if not isinstance(grid, list) or not all(isinstance(t, int) and not isinstance(t, bool) for t in grid):
        raise BundleError(f"field scheduler.timesteps must be a list of integers, got {grid!r:.80}")
    values = []
    for key in ("sigma_data", "timestep_scaling") if kind == "consistency" else ():
        v = _field(sch, key, "scheduler")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise BundleError(f"field scheduler.{key} must be a number, got {v!r:.40}")
        values.append(float(v))
    try:
        return Consistency(tuple(grid), *values) if kind == "consistency" else Progressive(tuple(grid))
    except ValueError as e:
        raise BundleError(f"field scheduler: {e}") from None


def validate_meta(meta: Mapping, *, require_files: bool = True) -> None:
    """Raise :class:`BundleError` naming the first problem of a model.json dict."""
    w = "model.json"
    fv = _field(meta, "format_version", w)
    if fv != FORMAT_VERSION:
        raise BundleError(f"unknown format_version {fv!r}; this server reads format_version {FORMAT_VERSION}")
    for key in ("name", "version"):
        v = _str(meta, key, w)
        if not _NAME_RE.match(v):
            raise BundleError(f"field {key} {v!r} must match {_NAME_RE.pattern}")
    algo = _field(meta, "algo", w)
    if algo not in ("dp", "dpag"):
        raise BundleError(f"field algo must be 'dp' or 'dpag', got {algo!r}")
    _str(meta, "created", w)
    spec = _field(meta, "obs_spec", w)
    if not isinstance(spec, Mapping) or not spec:
        raise BundleError("field obs_spec must be a non-empty object")
    for key, s in spec.items():
        ws = f"obs_spec[{key!r}]"
        if not isinstance(key, str) or not key:
            raise BundleError(f"obs_spec keys must be non-empty strings, got {key!r}")
        shape = _field(s, "shape", ws)
        if not isinstance(shape, list) or not all(type(x) is int and x > 0 for x in shape):
            raise BundleError(f"field {ws}.shape must be a list of positive integers, got {shape!r}")
        dtype = _field(s, "dtype", ws)
        if dtype not in OBS_DTYPES:
            raise BundleError(f"field {ws}.dtype must be one of {OBS_DTYPES}, got {dtype!r}")
        if not isinstance(_field(s, "image", ws), bool):
            raise BundleError(f"field {ws}.image must be true or false")
    a = _int(meta, "action_dim", w)
    h = _int(meta, "horizon", w)
    try:
        check_n_action_steps(_int(meta, "n_action_steps", w), h, _int(meta, "n_obs_steps", w))
    except ValueError as e:
        raise BundleError(str(e)) from None
    sch = _field(meta, "scheduler", w)
    kind = _field(sch, "type", "scheduler")
    if kind not in SCHEDULER_TYPES:
        raise BundleError(f"field scheduler.type must be one of {list(SCHEDULER_TYPES)}, got {kind!r}")
    for key, want in (("beta_schedule", "squaredcos_cap_v2"), ("prediction_type", "epsilon")):
        got = _field(sch, key, "scheduler")
        if got != want:
            raise BundleError(
                f"field scheduler.{key} must be {want!r} (the only one this server implements), got {got!r}"
            )
    k = _int(sch, "num_train_timesteps", "scheduler")
    most = k
    student = scheduler_student(sch)
    if student is not None:
        if student.timesteps[-1] >= k:
            raise BundleError(f"field scheduler.timesteps must lie in [0, {k}), got {list(student.timesteps)}")
        most = len(student.timesteps)
    if not isinstance(_field(sch, "clip_sample", "scheduler"), bool):
        raise BundleError("field scheduler.clip_sample must be true or false")
    cr = _field(sch, "clip_sample_range", "scheduler")
    if isinstance(cr, bool) or not isinstance(cr, (int, float)) or not (cr > 0 and math.isfinite(cr)):
        raise BundleError(f"field scheduler.clip_sample_range must be a positive number, got {cr!r}")
    inf = _field(meta, "inference", w)
    d = _int(inf, "default_steps", "inference")
    m = _int(inf, "max_steps", "inference")
    if not d <= m <= most:
        bound = "num_train_timesteps" if kind == "ddpm" else "len(scheduler.timesteps)"
        raise BundleError(f"need inference.default_steps ({d}) <= max_steps ({m}) <= {bound} ({most})")
    norm = _field(meta, "normalizer", w)
    act = _field(norm, "action", "normalizer")
    _floats(_field(act, "scale", "normalizer.action"), a, "normalizer.action.scale", nonzero=True)
    _floats(_field(act, "offset", "normalizer.action"), a, "normalizer.action.offset")
    rel = norm.get("action_relative")
    if rel is not None:
        to = _field(rel, "to", "normalizer.action_relative")
        if to not in spec or spec[to]["image"] or math.prod(spec[to]["shape"]) < a:
            raise BundleError(
                f"normalizer.action_relative.to must name a low-dim key of obs_spec with at least action_dim={a}"
                f" coordinates, got {to!r}"
            )
        where = "normalizer.action_relative"
        _floats(_field(rel, "scale", where), h * a, f"{where}.scale (horizon x action_dim)", nonzero=True)
        _floats(_field(rel, "offset", where), h * a, f"{where}.offset (horizon x action_dim)")
    obs_norm = norm.get("obs", {})
    if not isinstance(obs_norm, Mapping):
        raise BundleError("field normalizer.obs must be an object")
    for k, v in obs_norm.items():
        if k not in spec or spec[k]["image"]:
            raise BundleError(f"normalizer.obs names {k!r}, which is not a low-dim key of obs_spec")
        n = math.prod(spec[k]["shape"])
        _floats(_field(v, "scale", f"normalizer.obs.{k}"), n, f"normalizer.obs.{k}.scale", nonzero=True)
        _floats(_field(v, "offset", f"normalizer.obs.{k}"), n, f"normalizer.obs.{k}.offset")
    if not isinstance(_field(meta, "training", w), Mapping):
        raise BundleError("field training must be an object")
    if require_files:
        files = _field(meta, "files", w)
        if not isinstance(files, Mapping):
            raise BundleError("field files must be an object")
        for fname in (OBS_ENCODER, NOISE_PRED):
            if fname not in files:
                raise BundleError(f"field files lists no {fname}")
        for fname, entry in files.items():
            _check_file_name(fname)
            sha = _field(entry, "sha256", f"files[{fname!r}]")
            if not isinstance(sha, str) or not _SHA_RE.match(sha):
                raise BundleError(f"field files[{fname!r}].sha256 must be 64 lowercase hex digits, got {sha!r:.80}")


def _check_file_name(fname: Any) -> None:
    if not isinstance(fname, str) or fname == MODEL_JSON or not _NAME_RE.match(fname):
        raise BundleError(f"bad bundle file name {fname!r}: a plain file name other than {MODEL_JSON} is required")


# ------------------------------------------------------------------------------------------ read / write


@dataclass(frozen=True)
class Bundle:
    """A verified bundle: its directory and its parsed model.json."""

    path: Path
    meta: dict

    @property
    def name(self) -> str:
        return self.meta["name"]

    @property
    def version(self) -> str:
        return self.meta["version"]

    @property
    def obs_spec(self) -> dict:
        return self.meta["obs_spec"]

    @property
    def horizon(self) -> int:
        return self.meta["horizon"]

    @property
    def action_dim(self) -> int:
        return self.meta["action_dim"]

    @property
    def n_obs_steps(self) -> int:
        return self.meta["n_obs_steps"]

    @property
    def n_action_steps(self) -> int:
        return self.meta["n_action_steps"]

    @property
    def num_train_timesteps(self) -> int:
        return self.meta["scheduler"]["num_train_timesteps"]

    @property
    def default_steps(self) -> int:
        return self.meta["inference"]["default_steps"]

    @functools.cached_property
    def student(self) -> Student | None:
        """A distilled student's sampler, or None for DDPM / DDIM."""
        return scheduler_student(self.meta["scheduler"])

    @property
    def max_steps(self) -> int:
        return self.meta["inference"]["max_steps"]

    @functools.cached_property
    def obs_limits(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Low-dim key -> (scale, offset) of its normaliser as float64 arrays (parsed once, not per request)."""
        return {
            k: (np.asarray(v["scale"], dtype=np.float64), np.asarray(v["offset"], dtype=np.float64))
            for k, v in self.meta["normalizer"].get("obs", {}).items()
        }

    @functools.cached_property
    def action_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(scale, offset) of the action normaliser as float64 arrays (parsed once, not per request)."""
        act = self.meta["normalizer"]["action"]
        return np.asarray(act["scale"], dtype=np.float64), np.asarray(act["offset"], dtype=np.float64)

    @functools.cached_property
    def action_decoding(self) -> tuple[np.ndarray, np.ndarray, str | None]:
        """How the network's normalised chunk becomes robot units: (scale, offset) broadcastable to (horizon,
        action_dim) and the key whose newest observation's first action_dim coordinates are then added (None: the
        chunk is absolute), from normalizer.action_relative when the bundle has it, else normalizer.action."""
        rel = self.meta["normalizer"].get("action_relative")
        if rel is None:
            return (*self.action_limits, None)
        shape = (self.horizon, self.action_dim)
        scale, offset = (np.asarray(rel[k], dtype=np.float64).reshape(shape) for k in ("scale", "offset"))
        return scale, offset, rel["to"]

    def public_info(self) -> dict:
        """What GET /v1/models/{name} shows: model.json without the file hashes, plus the request shapes."""
        info = {k: v for k, v in self.meta.items() if k != "files"}  # keeps manifest_sha256: what is served
        info["request_shapes"] = {k: [self.n_obs_steps, *s["shape"]] for k, s in self.obs_spec.items()}
        return info


MANIFEST_DIGEST = "manifest_sha256"


def manifest_digest(meta: Mapping) -> str:
    """sha256 of model.json's content (canonical JSON: sorted keys, no whitespace) without this digest itself, so
    a changed field (a normaliser offset, a step count) is caught like a changed graph file."""
    body = {k: v for k, v in meta.items() if k != MANIFEST_DIGEST}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def read_bundle(bundle_dir: os.PathLike | str) -> Bundle:
    """Parse and verify a bundle directory; raise :class:`BundleError` naming the problem."""
    path = Path(bundle_dir)
    mj = path / MODEL_JSON
    if not path.is_dir():
        raise BundleError(f"{path}: not a directory")
    if not mj.is_file():
        raise BundleError(f"{path}: missing file {MODEL_JSON}")
    try:
        meta = json.loads(mj.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BundleError(f"{path}: {MODEL_JSON} is not valid JSON: {e}") from None
    try:
        validate_meta(meta)
    except BundleError as e:
        raise BundleError(f"{path}: {e}") from None
    recorded = meta.get(MANIFEST_DIGEST)
    if recorded is None:
        raise BundleError(
            f"{path}: {MODEL_JSON} has no {MANIFEST_DIGEST} (written before manifests were hashed; re-export it)"
        )
    if recorded != manifest_digest(meta):
        raise BundleError(
            f"{path}: {MODEL_JSON} was changed after it was written: {MANIFEST_DIGEST} says "
            f"{recorded}, its content hashes to {manifest_digest(meta)}"
        )
    for fname, entry in meta["files"].items():
        fp = path / fname
        if not fp.is_file():
            raise BundleError(f"{path}: missing file {fname} (listed in {MODEL_JSON})")
        got = sha256_file(fp)
        if got != entry["sha256"]:
            raise BundleError(f"{path}: wrong sha256 of {fname}: model.json says {entry['sha256']}, file has {got}")
    unlisted = sorted(
        p.name for p in path.iterdir() if p.is_file() and p.name != MODEL_JSON and p.name not in meta["files"]
    )
    if unlisted:
        raise BundleError(f"{path}: files not listed (so not verified) in {MODEL_JSON}: {', '.join(unlisted)}")
    return Bundle(path=path, meta=meta)


def write_bundle(
    out_dir: os.PathLike | str, meta: BundleMeta | Mapping, files: Mapping[str, bytes | os.PathLike | str]
) -> Path:
    """Write a bundle: ``files`` maps file name -> bytes, or -> path of a file to copy (a path already inside
    ``out_dir`` under that name stays where it is). ``meta`` is a :class:`BundleMeta`, or the map of an existing
    bundle's model.json (to copy or re-version it). The sha256 of every file goes into ``meta["files"]``;
    ``format_version`` and ``created`` are filled in when absent.  The result is read back with
    :func:`read_bundle` before returning, so a bundle this writes is one the server loads.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = meta.to_json() if isinstance(meta, BundleMeta) else json.loads(json.dumps(dict(meta)))  # a JSON copy
    meta.setdefault("format_version", FORMAT_VERSION)
    meta.setdefault("created", _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))
    meta.pop("files", None)
    validate_meta(meta, require_files=False)
    for fname in (OBS_ENCODER, NOISE_PRED):
        if fname not in files:
            raise BundleError(f"write_bundle: files has no {fname}")
    hashes = {}
    for fname, src in files.items():
        _check_file_name(fname)
        dst = out / fname
        if isinstance(src, (bytes, bytearray, memoryview)):
            dst.write_bytes(bytes(src))
        else:
            src = Path(src)
            if not src.is_file():
                raise BundleError(f"write_bundle: source file for {fname} does not exist: {src}")
            if not (dst.exists() and os.path.samefile(src, dst)):
                shutil.copyfile(src, dst)
        hashes[fname] = {"sha256": sha256_file(dst)}
    meta["files"] = hashes
    meta.pop(MANIFEST_DIGEST, None)
    meta[MANIFEST_DIGEST] = manifest_digest(meta)
    tmp = out / (MODEL_JSON + ".tmp")
    tmp.write_text(json.dumps(meta, indent=2, sort_keys=False) + "\n", encoding="utf-8")
    os.replace(tmp, out / MODEL_JSON)
    read_bundle(out)
    return out


# ------------------------------------------------------------------------------------------------ policy
