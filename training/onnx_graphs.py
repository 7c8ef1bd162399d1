"""The graphs `training.export` writes to ONNX.

`NoisePredGraph` is the same function as `ConditionalUnet1D.forward` written channel-last so that batching
pays on onnxruntime's CPU provider: its Conv kernel (MLAS) runs one im2col + GEMM per sample, with the
output channels as rows and the 16/8/4 positions as columns, so the weights are streamed once per sample
and a batch of 8 costs about 8 single calls.  Here every Conv1d / ConvTranspose1d is one MatMul of
(B * L, k * C_in) gathered windows by a (k * C_in, C_out) weight (the batch folded into the GEMM rows),
GroupNorm is a LayerNormalization over (L, C / groups), Mish is x * n / (n + 2) with n = e^x (e^x + 2)
(ONNX's Softplus kernel is scalar), and the FiLM linears of all residual blocks are one GEMM.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from training.model import DiffusionPolicy


class ObsEncoderGraph(torch.nn.Module):
    """The policy's observation encoder (normalisation and centre crop inside) as the graph of obs_encoder.onnx."""

    def __init__(self, policy: DiffusionPolicy, keys: list[str]):
        super().__init__()
        self.policy, self.keys = policy, keys

    def forward(self, *obs: torch.Tensor) -> torch.Tensor:
        return self.policy.global_cond(dict(zip(self.keys, obs)))


def _mish(x: torch.Tensor) -> torch.Tensor:
    """x * tanh(softplus(x)) from one Exp: tanh(log(1 + e)) = n / (n + 2), n = e (e + 2); exact to float32
    rounding, and e^20 already makes n / (n + 2) round to 1, so clamping there avoids inf / inf."""
    e = torch.exp(torch.clamp(x, max=20.0))
    n = e * (e + 2.0)
    return x * (n / (n + 2.0))


class _Conv(torch.nn.Module):
    """Conv1d on channel-last (B, L, C_in): gather the k-tap windows -> (B, L_out, k * C_in) @ (k * C_in, C_out)."""

    def __init__(self, conv: torch.nn.Conv1d, length: int):
        super().__init__()
        cout, cin, k = conv.weight.shape
        (stride,), (pad,), (dil,) = conv.stride, conv.padding, conv.dilation
        if conv.groups != 1 or dil != 1 or conv.bias is None:
            raise ValueError(f"channel-last export handles Conv1d with bias, groups=1, dilation=1, not {conv}")
        self.k, self.pad, self.pointwise = k, pad, k == 1 and pad == 0 and stride == 1
        self.lout = (length + 2 * pad - k) // stride + 1
        self.register_buffer("w", conv.weight.detach().permute(2, 1, 0).reshape(k * cin, cout).contiguous())
        self.register_buffer("b", conv.bias.detach().clone())
        self.register_buffer("taps", torch.arange(self.lout)[:, None] * stride + torch.arange(k)[None, :])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.pointwise:
            return torch.matmul(x, self.w) + self.b
        windows = F.pad(x, (0, 0, self.pad, self.pad))[:, self.taps].reshape(-1, self.lout, self.w.shape[0])
        return torch.matmul(windows, self.w) + self.b


class _ConvTranspose(torch.nn.Module):
    """ConvTranspose1d(C, C', 4, stride 2, padding 1) on channel-last (B, L, C) -> (B, 2L, C'):
    out[2m] = x[m-1] W[..., 3] + x[m] W[..., 1] and out[2m+1] = x[m] W[..., 2] + x[m+1] W[..., 0], as one MatMul
    of the windows (x[m-1], x[m], x[m+1]) by a (3C, 2C') weight."""

    def __init__(self, conv: torch.nn.ConvTranspose1d, length: int):
        super().__init__()
        w = conv.weight.detach()  # (C_in, C_out, k)
        cin, cout, k = w.shape
        if (k, conv.stride[0], conv.padding[0], conv.output_padding[0], conv.groups) != (4, 2, 1, 0, 1):
            raise ValueError(f"channel-last export handles ConvTranspose1d(k=4, stride=2, padding=1), not {conv}")
        zero = torch.zeros(cin, cout)
        even = torch.cat([w[:, :, 3], w[:, :, 1], zero])
        odd = torch.cat([zero, w[:, :, 2], w[:, :, 0]])
        self.register_buffer("w", torch.cat([even, odd], dim=1).contiguous())
        self.register_buffer("b", conv.bias.detach().repeat(2))
        self.length, self.cout = length, cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = self.length
        xp = F.pad(x, (0, 0, 1, 1))
        windows = torch.cat([xp[:, 0:n], xp[:, 1 : n + 1], xp[:, 2 : n + 2]], dim=-1)
        return (torch.matmul(windows, self.w) + self.b).reshape(-1, 2 * n, self.cout)


class _GroupNorm(torch.nn.Module):
    """GroupNorm on channel-last (B, L, C): LayerNormalization of (B, G, L, C / G), then the per-channel affine."""

    def __init__(self, gn: torch.nn.GroupNorm, length: int):
        super().__init__()
        self.groups, self.channels, self.length, self.eps = gn.num_groups, gn.num_channels, length, gn.eps
        self.register_buffer("w", gn.weight.detach().clone())
        self.register_buffer("b", gn.bias.detach().clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        per_group = self.channels // self.groups
        y = x.reshape(-1, self.length, self.groups, per_group).transpose(1, 2)
        y = F.layer_norm(y, (self.length, per_group), eps=self.eps)
        return y.transpose(1, 2).reshape(-1, self.length, self.channels) * self.w + self.b


class _ConvBlock(torch.nn.Module):
    """Conv1dBlock: conv, GroupNorm, Mish."""

    def __init__(self, block: torch.nn.Sequential, length: int):
        super().__init__()
        self.conv, self.norm = _Conv(block[0], length), _GroupNorm(block[1], length)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _mish(self.norm(self.conv(x)))


class _ResBlock(torch.nn.Module):
    """ConditionalResidualBlock1D with its FiLM (scale, bias) computed outside, in the shared FiLM GEMM."""

    def __init__(self, res: torch.nn.Module, length: int):
        super().__init__()
        self.block1, self.block2 = _ConvBlock(res.block1, length), _ConvBlock(res.block2, length)
        self.residual = _Conv(res.residual, length) if isinstance(res.residual, torch.nn.Conv1d) else None
        self.cout = res.cout

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        y = self.block1(x) * film[:, None, : self.cout] + film[:, None, self.cout :]
        return self.block2(y) + (x if self.residual is None else self.residual(x))


class NoisePredGraph(torch.nn.Module):
    """policy.unet (ConditionalUnet1D) as a channel-last graph of MatMuls; same inputs, outputs and function."""

    def __init__(self, policy: DiffusionPolicy):
        super().__init__()
        unet, n = policy.unet, policy.cfg.horizon
        self.step_encoder = unet.step_encoder
        films = []
        self.down = torch.nn.ModuleList()
        for res1, res2, downsample in unet.down:
            films += [res1.film[1], res2.film[1]]
            level = [_ResBlock(res1, n), _ResBlock(res2, n)]
            if isinstance(downsample, torch.nn.Conv1d):
                level.append(_Conv(downsample, n))
                n = level[-1].lout
            self.down.append(torch.nn.ModuleList(level))
        self.mid = torch.nn.ModuleList()
        for res in unet.mid:
            films.append(res.film[1])
            self.mid.append(_ResBlock(res, n))
        self.up = torch.nn.ModuleList()
        for res1, res2, upsample in unet.up:
            films += [res1.film[1], res2.film[1]]
            self.up.append(torch.nn.ModuleList([_ResBlock(res1, n), _ResBlock(res2, n), _ConvTranspose(upsample, n)]))
            n *= 2
        self.final_block, self.final_conv = _ConvBlock(unet.final[0], n), _Conv(unet.final[1], n)
        # every residual block's FiLM is Linear(Mish(cond)): one GEMM for all of them, split in forward order
        self.register_buffer("film_w", torch.cat([f.weight.detach() for f in films]).t().contiguous())
        self.register_buffer("film_b", torch.cat([f.bias.detach() for f in films]))
        self.film_sizes = [f.out_features for f in films]
        self.eps_scale = float(policy.cfg.sample_eps_scale)  # baked in: the server's sampler stays the plain one

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        cond = torch.cat([self.step_encoder(timestep), global_cond], dim=-1)
        films = iter(torch.split(torch.matmul(_mish(cond), self.film_w) + self.film_b, self.film_sizes, dim=-1))
        x, skips = sample, []  # (B, horizon, action_dim) is already channel-last
        for level in self.down:
            x = level[1](level[0](x, next(films)), next(films))
            skips.append(x)
            if len(level) == 3:
                x = level[2](x)
        for res in self.mid:
            x = res(x, next(films))
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=-1)
            x = upsample(res2(res1(x, next(films)), next(films)))
        eps = self.final_conv(self.final_block(x))
        return eps if self.eps_scale == 1.0 else eps * self.eps_scale
