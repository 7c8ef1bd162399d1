"""A lone request is computed on its caller's thread; requests that overlap still meet in the batcher
(server.batcher.Batcher.run_inline, server.service.LoneRequests, DPAG_INLINE_LONE_REQUESTS)."""

from __future__ import annotations

import asyncio
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from client import wire
from devkit.server_harness import ServerThread
from devkit.servers import request_obs
from server.batcher import Batcher, Job
from server.bundle import read_bundle
from server.config import Settings
from server.metrics import Metrics
from server.runtime import OrtPolicy
from server.service import LoneRequests

MP = {"content-type": "application/msgpack"}


def record_threads(policy: OrtPolicy) -> list[str]:
    """The name of the thread that computed each batch, appended as ``policy.predict`` runs."""
    names: list[str] = []
    predict = policy.predict

    def recorded(*args, **kwargs):
        names.append(threading.current_thread().name)
        return predict(*args, **kwargs)

    policy.predict = recorded  # type: ignore[method-assign]
    return names


def job(bundle, seed: int) -> Job:
    return Job(request_obs(bundle, seed), seed, bundle.default_steps, str(seed), "test", time.monotonic() + 30)


def test_run_inline_computes_on_the_callers_thread_only_when_the_model_is_idle(source_bundle):
    bundle = read_bundle(source_bundle)
    policy = OrtPolicy(bundle, intra_op_threads=1)
    threads = record_threads(policy)
    b = Batcher(bundle.name, policy, Metrics("test"), max_batch_size=8, max_queue_delay_s=0.5, capacity=8)
    try:
        first = job(bundle, 1)
        assert not b.run_inline(first)  # until a lone batch shows that requests do not overlap
        b.submit(first).result(10)
        assert threads == [f"dpag-batcher-{bundle.name}"]
        second = job(bundle, 2)
        assert b.run_inline(second) and second.future.done()
        assert threads[-1] == threading.current_thread().name
        alone = OrtPolicy(bundle, intra_op_threads=1)
        steps = bundle.default_steps
        want = alone.predict({k: v[None] for k, v in second.obs.items()}, alone.noise([2], steps), steps)
        np.testing.assert_array_equal(second.future.result().actions, want[0])
        assert second.future.result().batch_size == 1
        # two requests queued together form one batch; while they wait, nothing runs inline
        queued = [job(bundle, 3), job(bundle, 4)]
        futures = [b.submit(j) for j in queued]
        assert not b.run_inline(job(bundle, 5))
        assert [f.result(10).batch_size for f in futures] == [2, 2]
        assert not b.run_inline(job(bundle, 6))  # requests overlapped: the next one goes through the batcher too
    finally:
        b.close(0)
        b.join(5)
    assert not b.run_inline(job(bundle, 7))  # closed


def test_requests_read_in_one_loop_iteration_are_not_alone():
    lone = LoneRequests(enabled=True)

    async def request() -> bool:
        with lone.in_flight():
            alone = await lone.alone()
            await asyncio.sleep(0)  # its answer comes later: it stays in flight meanwhile
            return alone

    async def main() -> tuple[bool, list[bool]]:
        one = await request()
        together = await asyncio.gather(request(), request(), request())
        return one, list(together)

    one, together = asyncio.run(main())
    assert one is True and together == [False, False, False]
    assert lone.begun == 0
    off = LoneRequests(enabled=False)
    with off.in_flight():
        assert asyncio.run(off.alone()) is False


@pytest.mark.parametrize("inline", [True, False])
def test_lone_http_requests_skip_the_batchers_thread_and_concurrent_ones_still_batch(models_dir, inline):
    bundle = read_bundle(next(next(models_dir.iterdir()).iterdir()))
    s = Settings(
        models_dir=models_dir,
        max_queue_delay_ms=20.0,
        max_batch_size=8,
        ort_intra_threads=1,
        log_level="warning",
        inline_lone_requests=inline,
    )
    with ServerThread(s) as srv:
        batcher = srv.batcher(bundle.name)
        threads = record_threads(batcher.policy)
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            for i in range(6):
                r = c.post("/v1/predict", content=wire.packb({"obs": request_obs(bundle, i), "seed": i}), headers=MP)
                assert r.status_code == 200, r.text
        lone = threads[1:]  # the first request meets a batcher that has not yet seen a lone batch
        on_the_batcher = [name == batcher._thread.name for name in lone]
        assert on_the_batcher == [not inline] * 5
        barrier = threading.Barrier(8)

        def client(ci: int) -> None:
            with httpx.Client(base_url=srv.url, timeout=30) as c:
                barrier.wait()
                for i in range(3):
                    body = wire.packb({"obs": request_obs(bundle, ci), "seed": 100 * ci + i})
                    assert c.post("/v1/predict", content=body, headers=MP).status_code == 200

        before = len(threads)
        with ThreadPoolExecutor(8) as ex:
            list(ex.map(client, range(8)))
    assert len(threads) - before < 24, "8 concurrent clients formed no batch"
