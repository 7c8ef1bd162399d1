"""DP and DP-AG in torch: observation encoders, Diffusion Policy's ConditionalUnet1D, and the policy.

`DiffusionPolicy.forward(batch)` is the training loss (DP's noise matching plus, for algo "dpag", the
action-guided VJP latent, the cycle-consistent InfoNCE, the KL and optionally the likelihood term);
`DiffusionPolicy.predict_action(obs)` samples an unnormalised action chunk. At inference the VJP is not used:
the noise predictor is conditioned on the static feature, so DP-AG costs what DP costs to serve.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from training import diffusion, losses
from training.config import PolicyConfig

# ----------------------------------------------------------------------------------------------------------
# normalisation (Diffusion Policy's limits normaliser: each dimension to [-1, 1]; images [0, 255] -> [-1, 1])


def limits_stats(x: np.ndarray, range_eps: float = 1e-4, min_range: float = 0.0) -> dict:
    """scale/offset with normalised = x * scale + offset mapping [min, max] to [-1, 1] per dimension.

    A dimension narrower than ``min_range`` is widened to it about its centre, so it stays inside [-1, 1]
    without being blown up to the full range (e.g. a 4 mm height wobble)."""
    x = x.reshape(-1, x.shape[-1]).astype(np.float64)
    lo, hi = x.min(0), x.max(0)
    widen = np.maximum(min_range - (hi - lo), 0.0) / 2
    lo, hi = lo - widen, hi + widen
    rng = hi - lo
    flat = rng < range_eps
    scale = np.where(flat, 1.0, 2.0 / np.where(flat, 1.0, rng))
    offset = np.where(flat, -lo, -1.0 - scale * lo)
    return {"scale": scale.astype(np.float32).tolist(), "offset": offset.astype(np.float32).tolist()}


def relative_to(x: torch.Tensor, ref: torch.Tensor, m: int, order: str = "index") -> torch.Tensor:
    """Each consecutive group of m coordinates of x (B, T, dim) minus ref's first m; ``order`` "nearest" sorts the
    groups by their distance in the newest frame (nearest first) and keeps that order in every frame."""
    groups = x.reshape(*x.shape[:-1], -1, m) - ref[..., None, :m]
    if order == "nearest":
        rank = torch.argsort(groups[:, -1].square().sum(-1), dim=-1)  # (B, groups)
        groups = torch.gather(groups, 2, rank[:, None, :, None].expand_as(groups))
    return groups.reshape(x.shape)


class Normalizer(nn.Module):
    """Affine normalisation for the action and each low-dim key; parameters are buffers in the state dict."""

    def __init__(self, dims: dict[str, int]):
        super().__init__()
        self.keys = sorted(dims)
        for k, d in dims.items():
            self.register_buffer(f"{k}_scale", torch.ones(d))
            self.register_buffer(f"{k}_offset", torch.zeros(d))

    def set_stats(self, stats: dict) -> None:
        for k in self.keys:
            getattr(self, f"{k}_scale").copy_(torch.tensor(stats[k]["scale"]))
            getattr(self, f"{k}_offset").copy_(torch.tensor(stats[k]["offset"]))

    def stats(self) -> dict:
        return {
            k: {"scale": getattr(self, f"{k}_scale").tolist(), "offset": getattr(self, f"{k}_offset").tolist()}
            for k in self.keys
        }

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        return x * getattr(self, f"{key}_scale") + getattr(self, f"{key}_offset")

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        return (x - getattr(self, f"{key}_offset")) / getattr(self, f"{key}_scale")


# ----------------------------------------------------------------------------------------------------------
# observation encoders


def _group_norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(channels // 16, channels)  # Diffusion Policy's replace_bn_with_gn


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.norm1 = _group_norm(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = _group_norm(cout)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), _group_norm(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return F.relu(y + (x if self.down is None else self.down(x)))


class SpatialSoftmax(nn.Module):
    """Keypoints as the expected (x, y) of a per-channel spatial softmax (robomimic / Diffusion Policy)."""

    def __init__(self, channels: int, height: int, width: int, num_kp: int):
        super().__init__()
        self.kp = nn.Conv2d(channels, num_kp, 1)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, height), torch.linspace(-1, 1, width), indexing="ij")
        self.register_buffer("pos", torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=1))  # (H*W, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b = x.shape[0]
        attn = F.softmax(self.kp(x).flatten(2), dim=-1)  # (B, K, H*W)
        return (attn @ self.pos).reshape(b, -1)  # (B, 2K)


class ResNet18Encoder(nn.Module):
    """ResNet-18 with GroupNorm instead of BatchNorm and a spatial-softmax head, as Diffusion Policy uses."""

    def __init__(self, in_hw: tuple[int, int], num_kp: int, feature_dim: int, width: float = 1.0):
        super().__init__()
        c0 = round(64 * width)
        self.stem = nn.Sequential(
            nn.Conv2d(3, c0, 7, 2, 3, bias=False), _group_norm(c0), nn.ReLU(), nn.MaxPool2d(3, 2, 1)
        )
        layers, cin = [], c0
        for cout, stride in ((c0, 1), (2 * c0, 2), (4 * c0, 2), (8 * c0, 2)):
            layers += [BasicBlock(cin, cout, stride), BasicBlock(cout, cout, 1)]
            cin = cout
        self.layers = nn.Sequential(*layers)
        with torch.no_grad():
            _, c, h, w = self.layers(self.stem(torch.zeros(1, 3, *in_hw))).shape
        self.pool = SpatialSoftmax(c, h, w, num_kp)
        self.proj = nn.Linear(2 * num_kp, feature_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.pool(self.layers(self.stem(x))))


def crop(x: torch.Tensor, size: tuple[int, int], random: bool) -> torch.Tensor:
    """Crop (N, C, H, W) images: a random window per image in training, the centre at inference."""
    n, c, h, w = x.shape
    ch, cw = size
    if not random:
        top, left = (h - ch) // 2, (w - cw) // 2
        return x[:, :, top : top + ch, left : left + cw]
    top = torch.randint(0, h - ch + 1, (n,), device=x.device)
    left = torch.randint(0, w - cw + 1, (n,), device=x.device)
    rows = (top[:, None] + torch.arange(ch, device=x.device))[:, None, :, None]
    cols = (left[:, None] + torch.arange(cw, device=x.device))[:, None, None, :]
    return x[
        torch.arange(n, device=x.device)[:, None, None, None],
        torch.arange(c, device=x.device)[None, :, None, None],
        rows,
        cols,
    ]


class ObsEncoder(nn.Module):
    """Raw observations (B, n_obs_steps, *shape) per key -> static features h (B, n_obs_steps, feature_dim).

    Normalisation happens here, so the exported graph takes what a robot sends.
    """

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        spec = cfg.obs_spec
        lowdim = {k: int(np.prod(spec[k]["shape"])) for k in cfg.lowdim_keys}
        lowdim.update({name: lowdim[k] for name, (k, _, _) in cfg.relative_features.items()})
        self.normalizer = Normalizer(lowdim)
        self.feature_dim = 0
        self.mlp = None
        if lowdim and cfg.lowdim_encoder == "mlp":
            self.mlp = nn.Sequential(
                nn.Linear(sum(lowdim.values()), cfg.lowdim_hidden),
                nn.Mish(),
                nn.Linear(cfg.lowdim_hidden, cfg.lowdim_feature_dim),
            )
            self.feature_dim += cfg.lowdim_feature_dim
        elif lowdim:
            self.mlp = nn.Identity()
            self.feature_dim += sum(lowdim.values())
        self.cnns = nn.ModuleDict()
        for k in cfg.image_keys[:1] if cfg.share_image_encoder else cfg.image_keys:
            h, w, _ = spec[k]["shape"]
            hw = cfg.crop_shape or (h, w)
            self.cnns[k] = ResNet18Encoder(hw, cfg.spatial_softmax_keypoints, cfg.image_feature_dim, cfg.image_width)
        self.feature_dim += cfg.image_feature_dim * len(cfg.image_keys)

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        cfg = self.cfg
        b, t = next(iter(obs.values())).shape[:2]
        feats = []
        if self.mlp is not None:
            raw = {k: self._lowdim(obs, k).reshape(b, t, -1) for k in cfg.lowdim_keys}
            for name, (k, ref, m) in cfg.relative_features.items():
                raw[name] = relative_to(raw[k], raw[ref], m, cfg.obs_relative_order)
            x = torch.cat([self.normalizer.normalize(k, v) for k, v in raw.items()], dim=-1)
            feats.append(self.mlp(x))
        images = [self._image(obs[k]) for k in cfg.image_keys]
        if cfg.share_image_encoder and images:
            shared = next(iter(self.cnns.values()))(torch.cat(images))
            feats += [f.reshape(b, t, -1) for f in shared.chunk(len(images))]
        else:
            feats += [self.cnns[k](img).reshape(b, t, -1) for k, img in zip(cfg.image_keys, images)]
        return torch.cat(feats, dim=-1)

    def _image(self, x: torch.Tensor) -> torch.Tensor:
        """uint8 (B, T, H, W, 3) -> (B * T, 3, h, w) in [-1, 1], cropped while still uint8 (a quarter of the bytes)."""
        img = x.reshape(-1, *x.shape[2:]).permute(0, 3, 1, 2)
        if self.cfg.crop_shape is not None:
            img = crop(img, self.cfg.crop_shape, random=self.training)
        return img.float() / 127.5 - 1.0

    def _lowdim(self, obs: dict[str, torch.Tensor], key: str) -> torch.Tensor:
        x = obs[key].float()
        std = self.cfg.obs_noise.get(key, 0.0)
        return x + std * torch.randn_like(x) if self.training and std > 0 else x


# ----------------------------------------------------------------------------------------------------------
# Diffusion Policy's ConditionalUnet1D


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, device=t.device) * -(math.log(10000) / (half - 1)))
        arg = t.float()[:, None] * freq[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    def __init__(self, cin: int, cout: int, kernel: int, groups: int):
        super().__init__(nn.Conv1d(cin, cout, kernel, padding=kernel // 2), nn.GroupNorm(groups, cout), nn.Mish())


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks with FiLM (per-channel scale and bias from the condition) between them."""

    def __init__(self, cin: int, cout: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.block1 = Conv1dBlock(cin, cout, kernel, groups)
        self.block2 = Conv1dBlock(cout, cout, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.residual = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()
        self.cout = cout

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(cond).reshape(-1, 2, self.cout, 1).unbind(1)
        y = self.block1(x) * scale + bias
        return self.block2(y) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    def __init__(self, input_dim: int, global_cond_dim: int, cfg: PolicyConfig):
        super().__init__()
        dims = [input_dim, *cfg.down_dims]
        dsed, k, g = cfg.diffusion_step_embed_dim, cfg.kernel_size, cfg.n_groups
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, dsed * 4), nn.Mish(), nn.Linear(dsed * 4, dsed)
        )
        cond_dim = dsed + global_cond_dim
        in_out = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList(
            nn.ModuleList(
                [
                    ConditionalResidualBlock1D(cin, cout, cond_dim, k, g),
                    ConditionalResidualBlock1D(cout, cout, cond_dim, k, g),
                    nn.Conv1d(cout, cout, 3, 2, 1) if i < len(in_out) - 1 else nn.Identity(),
                ]
            )
            for i, (cin, cout) in enumerate(in_out)
        )
        mid = dims[-1]
        self.mid = nn.ModuleList([ConditionalResidualBlock1D(mid, mid, cond_dim, k, g) for _ in range(2)])
        self.up = nn.ModuleList(
            nn.ModuleList(
                [
                    ConditionalResidualBlock1D(cout * 2, cin, cond_dim, k, g),
                    ConditionalResidualBlock1D(cin, cin, cond_dim, k, g),
                    nn.ConvTranspose1d(cin, cin, 4, 2, 1),
                ]
            )
            for cin, cout in reversed(in_out[1:])
        )
        start = cfg.down_dims[0]
        self.final = nn.Sequential(Conv1dBlock(start, start, k, g), nn.Conv1d(start, input_dim, 1))

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        """sample (B, T, input_dim), timestep (B,), global_cond (B, global_cond_dim) -> eps (B, T, input_dim)."""
        cond = torch.cat([self.step_encoder(timestep), global_cond], dim=-1)
        x = sample.transpose(1, 2)
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = downsample(x)
        for res in self.mid:
            x = res(x, cond)
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(res2(res1(x, cond), cond))
        return self.final(x).transpose(1, 2)


# ----------------------------------------------------------------------------------------------------------
# the policy


def chunk_mse(pred: torch.Tensor, target: torch.Tensor, reduction: str) -> torch.Tensor:
    """Squared error of (B, H, A) chunks, mean over the batch: "sum" over each chunk (the paper's
    ||eps_theta - eps||^2) or "mean" over its elements (Diffusion Policy's F.mse_loss); they differ by H x A."""
    if reduction == "mean":
        return F.mse_loss(pred, target)
    if reduction == "sum":
        return (pred - target).pow(2).flatten(1).sum(1).mean()
    raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")


class DiffusionPolicy(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        self.obs_encoder = ObsEncoder(cfg)
        feat = self.obs_encoder.feature_dim
        self.unet = ConditionalUnet1D(cfg.action_dim, feat * cfg.n_obs_steps, cfg)
        self.action_normalizer = Normalizer({"action": cfg.action_dim})
        # per-row statistics of the actions relative to the reference (cfg.action_relative_to), (H * A,)
        self.relative_normalizer = (
            Normalizer({"action": cfg.horizon * cfg.action_dim}) if cfg.action_relative_to else None
        )
        self.register_buffer(
            "alphas_cumprod",
            torch.tensor(diffusion.alphas_cumprod(cfg.num_train_timesteps, cfg.beta_schedule), dtype=torch.float32),
        )
        # DP-AG posterior heads, created last so that DP and DP-AG with one seed share every other weight
        head_in = feat + (cfg.horizon * cfg.action_dim if cfg.posterior_input == "feature_action" else 0)
        self.logvar_head = nn.Linear(head_in, feat) if cfg.algo == "dpag" else None
        self.mu_head = nn.Linear(head_in, feat) if cfg.algo == "dpag" and not cfg.reference else None

    def set_normalizer(self, stats: dict) -> None:
        """stats: {"action": {...}, <low-dim key>: {...}} as made by `limits_stats`, and with
        ``cfg.action_relative_to`` "action_relative": {...} (`training.data.action_relative_stats`)."""
        self.action_normalizer.set_stats({"action": stats["action"]})
        self.obs_encoder.normalizer.set_stats(stats)
        if self.relative_normalizer is not None:
            self.relative_normalizer.set_stats({"action": stats["action_relative"]})

    def normalizer_stats(self) -> dict:
        """The bundle's ``normalizer``: the action's and each observation key's (derived features stay in the
        graph), and for relative actions their reference key and per-row statistics."""
        obs = {k: v for k, v in self.obs_encoder.normalizer.stats().items() if k in self.cfg.obs_spec}
        out = {"action": self.action_normalizer.stats()["action"], "obs": obs}
        if self.relative_normalizer is not None:
            out["action_relative"] = {"to": self.cfg.action_relative_to, **self.relative_normalizer.stats()["action"]}
        return out

    def _action_reference(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, 1, A): the first A coordinates of the reference key's newest observation."""
        ref = obs[self.cfg.action_relative_to]
        return ref.reshape(*ref.shape[:2], -1)[:, -1:, : self.cfg.action_dim].float()

    def encode_action(self, action: torch.Tensor, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Robot-unit action chunks (B, H, A) -> the network's normalised units (relative to the reference when
        ``cfg.action_relative_to`` is set)."""
        if self.relative_normalizer is None:
            return self.action_normalizer.normalize("action", action)
        rel = (action - self._action_reference(obs)).flatten(1)
        return self.relative_normalizer.normalize("action", rel).reshape(action.shape)

    def decode_action(self, x: torch.Tensor, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """The inverse of :meth:`encode_action`."""
        if self.relative_normalizer is None:
            return self.action_normalizer.unnormalize("action", x)
        rel = self.relative_normalizer.unnormalize("action", x.flatten(1)).reshape(x.shape)
        return rel + self._action_reference(obs)

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Training loss on a batch {"obs": {key: (B, To, ...)}, "action": (B, horizon, A)}; returns (loss, terms)."""
        cfg = self.cfg
        a0 = self.encode_action(batch["action"], batch["obs"])
        h = self.obs_encoder(batch["obs"])  # static features (B, To, F)
        if cfg.algo == "dpag" and not h.requires_grad:
            h = h.requires_grad_()  # identity low-dim features: the VJP still needs d eps / d h
        noise = torch.randn_like(a0)
        same_step = cfg.algo == "dpag" and cfg.contrastive_negatives == "same_step"
        t = torch.randint(0, cfg.num_train_timesteps, (1 if same_step else a0.shape[0],), device=a0.device)
        t = t.expand(a0.shape[0])
        a_k = diffusion.add_noise(a0, noise, t, self.alphas_cumprod)
        if cfg.algo == "dpag" and cfg.static_latent == "sample":  # Eq. 2: z_t = mu + sigma * eps
            mu0, logvar0 = self.posterior(h, a_k)
            h = mu0 + torch.exp(0.5 * logvar0) * torch.randn_like(mu0)
        eps_k = self.unet(a_k, t, h.flatten(1))
        target = cfg.target_scale * noise
        loss_dp = chunk_mse(eps_k, target, cfg.dp_reduction)
        terms = {"loss_dp": loss_dp}
        if cfg.algo == "dp":
            return loss_dp, terms

        ref = cfg.reference
        mu, logvar = self.posterior(h, a_k)
        g = losses.vjp(eps_k, h, create_graph=not ref)
        if ref:
            g = F.normalize(g.detach(), dim=-1)
        z_tilde = mu + cfg.gamma * torch.exp(0.5 * logvar) * g
        if ref and not cfg.lambda_lh:
            with torch.no_grad():  # a stop-gradient target: no graph to record (the gradient is the same)
                eps_tilde = self.unet(a_k, t, z_tilde.flatten(1))
        else:
            eps_tilde = self.unet(a_k, t, z_tilde.flatten(1))
        terms["loss_lh"] = chunk_mse(eps_tilde, target, cfg.dp_reduction)  # before the reference's stop-gradient
        if ref:
            eps_tilde = eps_tilde.detach()
        terms["loss_cont"] = losses.info_nce(eps_k, eps_tilde, cfg.tau, exclude_positive=not ref)
        prior = None if ref else (h.detach() if cfg.kl_stop_prior_grad else h)
        terms["loss_kl"] = losses.kl_to_prior(mu, logvar, prior, reduce=cfg.kl_reduction)
        with torch.no_grad():  # what the DP-AG terms are doing, logged beside them (docs/training.md, "DP-AG's terms")
            terms["info_nce_floor"] = torch.tensor(losses.info_nce_floor(len(h), cfg.tau, exclude_positive=not ref))
            step = cfg.gamma * torch.exp(0.5 * logvar) * g
            terms["vjp_step_to_feature"] = (step.flatten(1).norm(dim=1) / h.flatten(1).norm(dim=1)).mean()
            gap = (eps_tilde - eps_k).flatten(1).norm(dim=1) / eps_k.flatten(1).norm(dim=1)
            terms["eps_tilde_gap"] = gap.mean()
        loss = loss_dp
        for name, weight in (("loss_cont", cfg.lambda_cont), ("loss_kl", cfg.lambda_kl), ("loss_lh", cfg.lambda_lh)):
            if weight:
                loss = loss + weight * terms[name]
        return loss, terms

    def posterior(self, h: torch.Tensor, a_k: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The posterior heads' mean and clamped log-variance from the features h (B, To, F), and with
        ``posterior_input`` "feature_action" the noisy chunk a_k (B, H, A) beside each step's feature."""
        x = h
        if self.cfg.posterior_input == "feature_action":
            x = torch.cat([h, a_k.flatten(1)[:, None, :].expand(-1, h.shape[1], -1)], dim=-1)
        logvar = self.logvar_head(x).clamp(*self.cfg.logvar_clamp)
        return (h if self.cfg.reference else self.mu_head(x)), logvar

    def global_cond(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        h = self.obs_encoder(obs)
        if self.cfg.algo == "dpag" and self.cfg.static_latent == "sample":
            h = self.posterior(h, None)[0]  # serving conditions on the static posterior's mean
        return h.flatten(1)

    @torch.no_grad()
    def predict_action(
        self,
        obs: dict[str, torch.Tensor],
        noise: torch.Tensor | None = None,
        num_steps: int | None = None,
        normalized: bool = False,
        known: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Sample an action chunk (B, horizon, A); `noise` (B, n_noise, H, A) fixes every random draw; `known`
        (normalised, B x H x A) and `mask` (B x H x 1) inpaint rows as the server does (`diffusion.sample`)."""
        cfg = self.cfg
        num_steps = num_steps or cfg.num_inference_steps
        cond = self.global_cond(obs)
        if noise is None:
            n = diffusion.n_noise(num_steps, cfg.num_train_timesteps, cfg.student)
            noise = torch.randn(cond.shape[0], n, cfg.horizon, cfg.action_dim, device=cond.device)
        ac = self.alphas_cumprod.double().cpu().numpy()
        scale = cfg.sample_eps_scale
        eps = (lambda x, t: self.unet(x, t, cond)) if scale == 1.0 else (lambda x, t: scale * self.unet(x, t, cond))
        x = diffusion.sample(eps, noise, num_steps, ac, cfg.clip_sample_range, known, mask, cfg.student)
        return x if normalized else self.decode_action(x, obs)


class EMA:
    """Exponential moving average of the weights with Diffusion Policy's schedule:
    decay = 1 - (1 + step) ** -power, capped at max_decay (power 0.75)."""

    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999):
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.max_decay = power, max_decay
        self.step = 0

    def decay(self) -> float:
        return 0.0 if self.step <= 0 else min(1 - (1 + self.step) ** -self.power, self.max_decay)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay()
        ema_params = list(self.model.parameters())
        torch._foreach_mul_(ema_params, d)
        torch._foreach_add_(ema_params, [p.detach() for p in model.parameters()], alpha=1 - d)
        torch._foreach_copy_(list(self.model.buffers()), list(model.buffers()))
        self.step += 1

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "step": self.step}

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.step = int(state["step"])
