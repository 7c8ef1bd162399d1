"""One dataclass of documented defaults for DP and DP-AG (LeRobot's configuration_* style).

`PolicyConfig` fixes the architecture and the loss; it is stored as JSON beside every checkpoint and is
enough to rebuild the model. The `preset` chooses between the paper's equations and the authors' released
code where the two differ (see the preset table in docs/training.md); every other field applies to both presets.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field

from client.protocol import check_n_action_steps
from server.sampler import Consistency, Progressive, Student, max_steps
from training.cli import key_values, relative_groups

PRESETS = ("paper", "reference")
ALGOS = ("dp", "dpag")
LOWDIM_ENCODERS = ("mlp", "identity")
REDUCTIONS = ("sum", "mean")
RELATIVE_ORDERS = ("index", "nearest")
STATIC_LATENTS = ("mean", "sample")
POSTERIOR_INPUTS = ("feature", "feature_action")
CONTRASTIVE_NEGATIVES = ("any_step", "same_step")


@dataclass
class PolicyConfig:
    # --- problem ---
    obs_spec: dict  # key -> {"shape": [...], "dtype": "float32"|"uint8", "image": bool} (DESIGN.md §2)
    action_dim: int
    horizon: int = 16  # actions predicted per chunk
    n_obs_steps: int = 2  # observations the policy is conditioned on
    n_action_steps: int = 8  # actions executed per chunk

    # --- observation encoders ---
    # low-dim keys: "mlp" (a Mish MLP per observation step) or "identity" (the normalised values themselves,
    # Diffusion Policy's low-dim policy and the released DP-AG hybrid policy)
    lowdim_encoder: str = field(default="mlp", metadata={"choices": LOWDIM_ENCODERS})
    # a low-dim dimension whose demonstrated range is narrower than this (in its own units) is normalised as if
    # it spanned this range; 0 is Diffusion Policy's limits normaliser (any range >= 1e-4 becomes [-1, 1])
    obs_min_range: float = 0.0
    # low-dim key -> std (in the key's own units) of Gaussian noise added to each of its observation steps in
    # training only: a proprioception key that predicts the next action by itself (the copycat shortcut of
    # behaviour cloning from observation histories) is made too noisy to copy, so the action must be read
    # from the keys that set it (candy_push: the pusher's own position against the candies')
    obs_noise: dict = field(default_factory=dict, metadata={"parse": key_values, "metavar": "KEY=STD"})
    # low-dim key -> [reference key, m]: also condition on each consecutive group of m of the key's coordinates minus
    # the reference's first m, computed inside the exported graph (candy_push: every candy's x, y relative to the
    # pusher's, so that "where is the candy from the pusher" is an input, not a difference the network must learn)
    obs_relative: dict = field(default_factory=dict, metadata={"parse": relative_groups, "metavar": "KEY=REF:M"})
    # how each relative feature's groups are ordered: "index" (as the key lists them) or "nearest" (by distance to
    # the reference in the newest frame, nearest first; the same order in every frame: candy_push's "the candy at
    # the pusher" becomes one fixed input instead of a choice among three the network must learn)
    obs_relative_order: str = field(default="index", metadata={"choices": RELATIVE_ORDERS})
    # > 0: relative features are normalised as value / obs_relative_range (a few cm of offset is then O(1), which
    # the limits normaliser over the whole workspace makes ~0.01); 0: the limits normaliser, as other keys
    obs_relative_range: float = 0.0
    # a low-dim key (or ""): the action rows are learned relative to the first action_dim coordinates of its
    # newest observation, each row with its own limits normaliser (the network outputs "from where I am now",
    # so the first rows' few mm of correction span the normaliser's range instead of ~1% of the workspace);
    # chunks leave the exported policy in absolute units as before (the bundle's normalizer.action_relative)
    action_relative_to: str = ""
    lowdim_hidden: int = 256  # MLP hidden width for the concatenated low-dimensional keys
    lowdim_feature_dim: int = 64  # MLP output width per observation step
    image_feature_dim: int = 64  # ResNet-18 + spatial-softmax output width per image key and step
    spatial_softmax_keypoints: int = 32
    crop_shape: tuple[int, int] | None = (84, 84)  # random crop in training, centre crop at inference
    # ResNet-18's channel widths (64, 128, 256, 512) times this; the blocks, strides, GroupNorm (16 channels a
    # group) and the spatial-softmax head are unchanged. 1 is Diffusion Policy's encoder; 0.25 is the smallest
    # (16 channels in the stem)
    image_width: float = 1.0
    # one ResNet for every camera (Diffusion Policy's share_rgb_model), the cameras stacked on its batch axis;
    # False: one per camera, as Diffusion Policy's image policies train by default
    share_image_encoder: bool = False

    # --- noise predictor: Diffusion Policy's ConditionalUnet1D ---
    down_dims: tuple[int, ...] = (64, 128, 256)  # Diffusion Policy's full size is (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 128

    # --- DDPM ---
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample_range: float = 1.0
    # default at inference; == num_train_timesteps -> DDPM, fewer -> DDIM (why 16: docs/results.md, "Denoising steps
    # against success")
    num_inference_steps: int = 16
    # a consistency-distilled student (training.distill): the ascending timestep grid it was distilled on (its
    # sampler's server.sampler.Consistency; at most len(grid) steps); empty for a DDPM-trained policy
    consistency_timesteps: tuple[int, ...] = ()
    consistency_sigma_data: float = 0.5  # the boundary scalings' sigma_data (LCM's 0.5)
    consistency_timestep_scaling: float = 10.0  # ... and timestep scaling (LCM's 10)
    # a progressively distilled student (training.distill --method progressive): the ascending timesteps it
    # samples DDIM at (server.sampler.Progressive); empty otherwise
    progressive_timesteps: tuple[int, ...] = ()
    # the sampler uses sample_eps_scale * eps_theta (1: the ordinary sampler; the released DP-AG code's sampler
    # passes its noise/0.4-trained output, about 2.5 eps, to the scheduler: a lower-temperature sampler)
    sample_eps_scale: float = 1.0

    # the network is trained to predict target_scale * eps (the released DP-AG code trains on noise / 0.4, i.e.
    # 2.5; with sample_eps_scale 1 its sampler then sees about 2.5 eps, as the released sampler does)
    target_scale: float = 1.0
    # L_DP over one chunk: "sum" over horizon x action_dim (the paper's Eq. 3, ||eps_theta - eps||^2) or "mean"
    # (Diffusion Policy's and the released code's F.mse_loss); None takes the preset's reading (paper: sum,
    # reference: mean; DP alone: mean). Under Adam it only sets L_DP's weight against the DP-AG terms: H x A.
    dp_reduction: str | None = field(default=None, metadata={"choices": REDUCTIONS})

    # --- DP-AG ---
    algo: str = field(default="dpag", metadata={"choices": ALGOS})  # "dp" switches every DP-AG addition off
    # the paper's equations or the authors' released code where the two differ (docs/training.md, preset table)
    preset: str = field(default="paper", metadata={"choices": PRESETS})
    gamma: float = 1.0  # VJP strength in z~ = mu + gamma * sigma * VJP
    tau: float = 0.8  # InfoNCE temperature
    lambda_cont: float = 1.0  # weight of the cycle-consistent InfoNCE loss
    lambda_kl: float = 1.0  # weight of the KL term
    lambda_lh: float = 0.0  # weight of the likelihood loss ||eps_theta(a^k, z~, k) - eps||^2 (Appendix H.2)
    logvar_clamp: tuple[float, float] = (-10.0, 2.0)
    # KL over the latent: "sum" over its dims (Eq. 16) or "mean" over elements (released code); None: the preset's
    kl_reduction: str | None = field(default=None, metadata={"choices": REDUCTIONS})
    kl_stop_prior_grad: bool = False  # ablation: the paper preset's prior mean N(h, I) as a stop-gradient
    # Where this implementation departs from the paper's equations, each as a flag (docs/training.md, preset table):
    # the static path's latent: "mean" conditions eps_k on the encoder's feature h (both presets, as the released
    # code does); "sample" draws z_t = mu + sigma * eps (Eq. 2) in training and conditions on mu when serving
    static_latent: str = field(default="mean", metadata={"choices": STATIC_LATENTS})
    # what the posterior heads (mu, sigma of the evolved latent) read: "feature", h alone; "feature_action", h and
    # the noisy action chunk a^k, as Eq. 14's q(z~ | z_t, a^k) does
    posterior_input: str = field(default="feature", metadata={"choices": POSTERIOR_INPUTS})
    # the InfoNCE's negatives: "any_step", the mini-batch's other samples, each at its own diffusion step; "same_step",
    # one diffusion step k drawn for the whole mini-batch, so L_cont compares predictions at one k as the paper
    # defines it
    contrastive_negatives: str = field(default="any_step", metadata={"choices": CONTRASTIVE_NEGATIVES})

    def __post_init__(self):
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {self.algo!r}")
        if self.lowdim_encoder not in LOWDIM_ENCODERS:
            raise ValueError(f"lowdim_encoder must be one of {LOWDIM_ENCODERS}, got {self.lowdim_encoder!r}")
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {PRESETS}, got {self.preset!r}")
        if not self.obs_spec:
            raise ValueError("obs_spec is empty: a policy needs at least one observation key")
        for name, choices in (
            ("static_latent", STATIC_LATENTS),
            ("posterior_input", POSTERIOR_INPUTS),
            ("contrastive_negatives", CONTRASTIVE_NEGATIVES),
        ):
            if getattr(self, name) not in choices:
                raise ValueError(f"{name} must be one of {choices}, got {getattr(self, name)!r}")
        if self.static_latent == "sample" and self.posterior_input == "feature_action":
            raise ValueError(
                "static_latent 'sample' serves the posterior mean, which posterior_input 'feature_action' makes depend"
                " on the noisy action chunk a policy does not have when serving: set one of them"
            )
        check_n_action_steps(self.n_action_steps, self.horizon, self.n_obs_steps)
        for k, std in self.obs_noise.items():
            if k not in self.obs_spec or self.obs_spec[k]["image"]:
                known = sorted(q for q, s in self.obs_spec.items() if not s["image"])
                raise ValueError(f"obs_noise key {k!r} is not a low-dim observation key; they are {known}")
            if not (std >= 0 and math.isfinite(std)):
                raise ValueError(f"obs_noise[{k!r}] must be a finite std >= 0, got {std}")
        lowdim = {q: int(math.prod(s["shape"])) for q, s in self.obs_spec.items() if not s["image"]}
        for k, (ref, m) in self.obs_relative.items():
            if k not in lowdim or ref not in lowdim:
                raise ValueError(
                    f"obs_relative {k!r} -> {ref!r}: both must be low-dim observation keys ({sorted(lowdim)})"
                )
            if not (isinstance(m, int) and 1 <= m <= lowdim[ref] and lowdim[k] % m == 0):
                raise ValueError(
                    f"obs_relative {k!r} -> {ref!r}: m={m!r} must divide {k}'s {lowdim[k]} coordinates and be at most"
                    f" {ref}'s {lowdim[ref]}"
                )
        if self.obs_relative_order not in RELATIVE_ORDERS:
            raise ValueError(f"obs_relative_order must be one of {RELATIVE_ORDERS}, got {self.obs_relative_order!r}")
        if not (self.obs_relative_range >= 0 and math.isfinite(self.obs_relative_range)):
            raise ValueError(f"obs_relative_range must be a finite number >= 0, got {self.obs_relative_range}")
        if self.action_relative_to:
            if lowdim.get(self.action_relative_to, 0) < self.action_dim:
                raise ValueError(
                    f"action_relative_to {self.action_relative_to!r} must be a low-dim observation key with at least"
                    f" action_dim={self.action_dim} coordinates; low-dim keys: {lowdim}"
                )
        if not (self.image_width > 0 and round(64 * self.image_width) >= 16 and round(64 * self.image_width) % 16 == 0):
            raise ValueError(
                f"image_width={self.image_width} must make ResNet-18's 64 stem channels a multiple of 16 that is at"
                " least 16 (GroupNorm keeps 16 channels a group): 0.25, 0.5, 0.75, 1, ..."
            )
        image_shapes = {tuple(s["shape"]) for s in self.obs_spec.values() if s["image"]}
        if self.share_image_encoder and len(image_shapes) > 1:
            raise ValueError(f"share_image_encoder needs every camera at one shape, got {sorted(image_shapes)}")
        if self.horizon % (2 ** (len(self.down_dims) - 1)):
            raise ValueError(f"horizon={self.horizon} must be divisible by 2**(len(down_dims)-1)")
        for name in ("sample_eps_scale", "target_scale"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a finite number > 0, got {v}")
        if self.dp_reduction is None:
            self.dp_reduction = "sum" if self.algo == "dpag" and self.preset == "paper" else "mean"
        if self.kl_reduction is None:
            self.kl_reduction = "sum" if self.preset == "paper" else "mean"
        for name in ("dp_reduction", "kl_reduction"):
            if getattr(self, name) not in REDUCTIONS:
                raise ValueError(f"{name} must be one of {REDUCTIONS}, got {getattr(self, name)!r}")
        self.consistency_timesteps = tuple(self.consistency_timesteps)
        self.progressive_timesteps = tuple(self.progressive_timesteps)
        if self.consistency_timesteps and self.progressive_timesteps:
            raise ValueError("a student is either a consistency or a progressive one: set one of their timesteps")
        student = self.student  # checks the grid
        if student is not None and student.timesteps[-1] >= self.num_train_timesteps:
            raise ValueError(f"a student's timesteps must lie in [0, {self.num_train_timesteps})")
        most = max_steps(self.num_train_timesteps, student)
        if not 1 <= self.num_inference_steps <= most:
            raise ValueError(f"num_inference_steps must be in [1, {most}]")
        self.down_dims = tuple(self.down_dims)
        self.logvar_clamp = tuple(self.logvar_clamp)
        if self.crop_shape is not None:
            self.crop_shape = tuple(self.crop_shape)

    @property
    def image_keys(self) -> list[str]:
        return sorted(k for k, s in self.obs_spec.items() if s["image"])

    @property
    def lowdim_keys(self) -> list[str]:
        return sorted(k for k, s in self.obs_spec.items() if not s["image"])

    @property
    def relative_features(self) -> dict[str, tuple[str, str, int]]:
        """Derived low-dim feature name -> (key, reference key, m), see ``obs_relative``."""
        return {f"{k}_minus_{ref}": (k, ref, m) for k, (ref, m) in sorted(self.obs_relative.items())}

    @property
    def reference(self) -> bool:
        return self.preset == "reference"

    @property
    def student(self) -> Student | None:
        """A distilled student's sampler, or None for a policy that samples with DDPM / DDIM."""
        if self.progressive_timesteps:
            return Progressive(self.progressive_timesteps)
        if not self.consistency_timesteps:
            return None
        return Consistency(self.consistency_timesteps, self.consistency_sigma_data, self.consistency_timestep_scaling)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2)

    @classmethod
    def from_dict(cls, d: dict) -> PolicyConfig:
        return cls(**d)


@dataclass
class TrainConfig:
    epochs: int = 100
    batch_size: int = 256  # Diffusion Policy uses 256 for low-dim tasks, 64 for images
    lr: float = 1e-4
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.95, 0.999)
    warmup_steps: int = 500
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    val_ratio: float = 0.1  # fraction of episodes held out for validation
    val_every: int = 1  # epochs between validation passes (sampled-chunk action MSE)
    val_batches: int = 2  # mini-batches of validation chunks sampled per pass
    checkpoint_every: int = 10
    seed: int = 0
    extra: dict = field(default_factory=dict)  # free-form: e.g. the task name for the bundle summary

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2)
