"""What the server answers over HTTP equals what the PyTorch policy it was exported from samples, for the
same observation and seed (the noise of DESIGN's seed contract), within export's parity tolerance."""

from __future__ import annotations

import httpx
import numpy as np
import torch

from client import wire
from devkit.server_harness import ServerThread
from server.config import Settings
from server.sampler import draw_noise
from training.export import example_obs


def test_http_chunks_equal_the_pytorch_policy(tiny_bundle, tiny_torch_policy):
    policy = tiny_torch_policy
    cfg = policy.cfg
    scale = policy.action_normalizer.action_scale.numpy()
    obs = {k: v[0] for k, v in example_obs(policy, 1, seed=7).items()}
    settings = Settings(
        models_dir=tiny_bundle.parent.parent, max_queue_delay_ms=0.0, ort_intra_threads=1, log_level="warning"
    )
    with ServerThread(settings) as srv:
        for steps in (cfg.num_train_timesteps, 10):
            r = httpx.post(
                srv.url + "/v1/predict",
                content=wire.packb({"obs": obs, "seed": 5, "num_inference_steps": steps}),
                headers={"content-type": "application/msgpack"},
                timeout=30,
            )
            assert r.status_code == 200, r.text
            served = wire.unpackb(r.content)["actions"]
            noise = torch.from_numpy(draw_noise(5, cfg.horizon, cfg.action_dim, steps, cfg.num_train_timesteps))[None]
            want = policy.predict_action(
                {k: torch.from_numpy(v)[None] for k, v in obs.items()}, noise=noise, num_steps=steps
            )[0].numpy()
            assert served.shape == (cfg.horizon, cfg.action_dim)
            assert np.abs((served - want) * scale).max() <= 1e-4  # normalised units, as export checks
