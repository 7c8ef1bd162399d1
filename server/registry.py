"""The served models: scans ``<models_dir>/<name>/<version>/`` and swaps the whole set atomically.

Per name the highest version that loads is served (numeric versions compare as numbers and rank above
other names); every bundle that fails is reported with its :class:`~server.bundle.BundleError` message.
A reload loads the new set first, then swaps it in under a lock; the old models' batchers stop taking
work and finish what they hold, so in-flight requests complete on the old model.
"""

from __future__ import annotations

import ctypes
import logging
import threading
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path

from server.batcher import Batcher, Job
from server.bundle import MODEL_JSON, Bundle, BundleError, read_bundle
from server.config import Settings
from server.decode_pool import DecodePool
from server.errors import ApiError, shown
from server.metrics import Metrics
from server.runtime import OrtPolicy, make_policy

log = logging.getLogger("dpag.server")

#: how long an unloaded model's batcher keeps computing what it already holds
RETIRE_DRAIN_S = 30.0


def _malloc_trim() -> None:
    """Hand the heap's free pages back to the OS (glibc; elsewhere nothing to do). A retired model's onnxruntime
    sessions are freed, but glibc keeps their pages: without this, RSS kept about 0.5 MB per reload."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _release(retired: list[ModelEntry]) -> None:
    """Once the retired models' batchers have finished what they held, drop them and return their memory."""
    for e in retired:
        e.batcher.join(RETIRE_DRAIN_S + 1.0)
    retired.clear()
    _malloc_trim()


@dataclass(frozen=True)
class ModelEntry:
    bundle: Bundle
    policy: OrtPolicy
    batcher: Batcher

    @property
    def name(self) -> str:
        return self.bundle.name


def version_key(v: str):
    return (1, int(v), "") if v.isdigit() else (0, 0, v)


class Registry:
    def __init__(self, settings: Settings, metrics: Metrics):
        self.settings = settings
        self.metrics = metrics
        self._lock = threading.Lock()
        self._entries: dict[str, ModelEntry] = {}
        self._names_found: set[str] = set()
        self.errors: list[str] = []
        self.loaded = False
        self.listeners: list[Callable[[dict[str, ModelEntry]], None]] = []
        self.decoder = DecodePool(settings.decode_workers, settings.decode_queue)

    # ------------------------------------------------------------------ reading
    @property
    def entries(self) -> dict[str, ModelEntry]:
        return self._entries

    def default_name(self) -> str | None:
        e = self._entries
        if self.settings.default_model:
            return self.settings.default_model if self.settings.default_model in e else None
        return min(e) if e else None

    def get(self, name: str | None) -> ModelEntry:
        e = self._entries
        if name is None:
            d = self.default_name()
            if d is None:
                if self.settings.default_model:
                    raise ApiError("not_ready", f"the default model {self.settings.default_model!r} is not loaded")
                raise ApiError("not_ready", f"no model is loaded (models directory {self.settings.models_dir})")
            return e[d]
        if name not in e:
            raise ApiError(
                "unknown_model",
                f"unknown model {shown(name)!r}; served: {sorted(e) or 'none'}",
                {"model": shown(name), "served": sorted(e)},
            )
        return e[name]

    def ready_problems(self) -> list[str]:
        problems = []
        if not self.loaded:
            problems.append("models are still loading")
        elif not self._entries:
            problems.append(f"no model is loaded from {self.settings.models_dir}")
        missing = sorted(self._names_found - set(self._entries))
        if missing:
            problems.append(f"no loadable version of: {', '.join(missing)}")
        if self.settings.default_model and self.loaded and self.settings.default_model not in self._entries:
            problems.append(f"default model {self.settings.default_model!r} is not loaded")
        return problems

    # ------------------------------------------------------------------ writing
    def submit(self, entry: ModelEntry, job: Job) -> Future | None:
        """Queue ``job`` on ``entry`` if that entry still takes work; None when it was swapped out meanwhile."""
        with self._lock:
            if not entry.batcher.accepting:
                return None
            return entry.batcher.submit(job)

    def _scan(self) -> tuple[dict[str, ModelEntry], set[str], list[str], set[tuple[str, str]]]:
        s = self.settings
        root = Path(s.models_dir)
        entries: dict[str, ModelEntry] = {}
        names: set[str] = set()
        errors: list[str] = []
        failed: set[tuple[str, str]] = set()
        if not root.is_dir():
            errors.append(f"models directory {root} does not exist")
            return entries, names, errors, failed
        for name_dir in sorted(p for p in root.iterdir() if p.is_dir()):
            versions = sorted(
                (p for p in name_dir.iterdir() if p.is_dir() and (p / MODEL_JSON).exists()),
                key=lambda p: version_key(p.name),
                reverse=True,
            )
            if not versions:
                continue
            names.add(name_dir.name)
            for vdir in versions:
                try:
                    bundle = read_bundle(vdir)
                    if (bundle.name, bundle.version) != (name_dir.name, vdir.name):
                        raise BundleError(
                            f"{vdir}: directory says {name_dir.name}/{vdir.name}, model.json says "
                            f"{bundle.name}/{bundle.version}"
                        )
                    policy = make_policy(
                        bundle,
                        s.runtime,
                        intra_op_threads=s.ort_intra_threads,
                        inter_op_threads=s.ort_inter_threads,
                        inference_precision=s.inference_precision,
                    )
                except BundleError as e:
                    errors.append(str(e))
                    failed.add((name_dir.name, vdir.name))
                    log.error("not serving %s: %s", vdir, e)
                    continue
                batcher = Batcher(
                    bundle.name,
                    policy,
                    self.metrics,
                    max_batch_size=s.max_batch_size,
                    max_queue_delay_s=s.max_queue_delay_ms / 1000.0,
                    capacity=s.queue_capacity,
                )
                entries[bundle.name] = ModelEntry(bundle, policy, batcher)
                break
        return entries, names, errors, failed

    def load(self) -> dict:
        """(Re)scan the models directory and swap the new set in atomically; returns a summary.

        A served version that now fails verification keeps serving from memory (it was verified when it was
        loaded), as Triton keeps a loaded version when its replacement fails; the reply and /readyz say so."""
        entries, names, errors, failed = self._scan()
        with self._lock:
            old = self._entries
            for name, e in old.items():
                new = entries.get(name)
                if (name, e.bundle.version) in failed and (
                    new is None or version_key(new.bundle.version) < version_key(e.bundle.version)
                ):
                    if new is not None:
                        new.batcher.close(0.0)
                    entries[name] = e
                    errors.append(
                        f"kept serving {name}/{e.bundle.version} as loaded before: its files on disk "
                        "now fail verification (see above)"
                    )
            self._entries, self._names_found, self.errors = entries, names, errors
            self.loaded = True
            retired = [e for name, e in old.items() if entries.get(name) is not e]
            for e in retired:
                e.batcher.close(RETIRE_DRAIN_S)
            del old
        self.metrics.models_loaded.set(len(entries))
        for fn in self.listeners:
            fn(entries)
        if retired:
            threading.Thread(target=_release, args=(retired,), name="dpag-release", daemon=True).start()
        return self.summary()

    def close(self, drain_s: float) -> None:
        with self._lock:
            entries = list(self._entries.values())
            for e in entries:
                e.batcher.close(drain_s)
        for e in entries:
            e.batcher.join(drain_s + 1.0)
        self.decoder.close()

    def summary(self) -> dict:
        return {
            "models": [
                {"name": e.name, "version": e.bundle.version, "algo": e.bundle.meta["algo"]}
                for e in self._entries.values()
            ],
            "default_model": self.default_name(),
            "errors": list(self.errors),
        }
