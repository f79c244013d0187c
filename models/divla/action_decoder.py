"""The diffusion action decoder: U-Net, reasoning injection, per-embodiment adapters, schedules.

Per-embodiment I/O (paper §3.1: "we simply initialized a new MLP layer" per embodiment). The
U-Net works in a shared latent action width; each embodiment owns three small modules:

* ``action_in``: Linear(D -> latent). The noisy chunk lives in the embodiment's own normalized
  action space (that is where noise is added and where DDIM steps), so something must lift it to
  the shared width. A linear map is the least that does; it is the input-side mirror of the
  output head. Zero-padding actions to a maximum width was the alternative, but it would give the
  U-Net meaningless channels and cap the widths of future robots.
* ``action_out``: MLP(latent -> hidden -> D), the paper's output head "at the bottom of the action
  decoder", predicting the noise in the embodiment's action space.
* ``state_encoder``: Linear(S -> state_embed_dim), since state widths differ between robots and the
  U-Net's global condition must have a fixed width.

A new embodiment therefore adds these three and reuses every other weight.

Schedules (diffusers): DDPM with 100 training steps and DDIM with 10 inference steps, cosine
("squaredcos_cap_v2") betas, epsilon prediction, ``clip_sample``. The scheduler math always runs
in float32: at t = 99 ``alpha_cumprod`` is ~2e-7, whose square root divides the sample; in bf16 or
fp16 that overflows or NaNs.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..common.data_parallel import WHOLE, Shard
from .configuration import DecoderConfig, EmbodimentConfig
from .mlp_denoiser import ConditionalMLPDenoiser
from .reasoning_injection import ReasoningInjection
from .unet1d import ConditionalUnet1D, block_embeddings


class EmbodimentIO(nn.Module):
    """One robot's adapters around the shared U-Net (see module docstring)."""

    def __init__(self, cfg: DecoderConfig, action_dim: int, state_dim: int):
        super().__init__()
        self.action_dim, self.state_dim = action_dim, state_dim
        self.action_in = nn.Linear(action_dim, cfg.latent_action_dim)
        self.action_out = nn.Sequential(
            nn.Linear(cfg.latent_action_dim, cfg.head_hidden_dim),
            nn.Mish(),
            nn.Linear(cfg.head_hidden_dim, action_dim),
        )
        self.state_encoder = nn.Linear(state_dim, cfg.state_embed_dim)


def make_schedulers(cfg: DecoderConfig):
    """The training (DDPMScheduler) and inference (DDIMScheduler) schedulers, one beta schedule."""
    # Imported here: diffusers takes ~2 s to import, which code that only reads configs skips.
    from diffusers import DDIMScheduler, DDPMScheduler

    common = {
        "num_train_timesteps": cfg.num_train_timesteps,
        "beta_schedule": cfg.beta_schedule,
        "clip_sample": cfg.clip_sample,
        "clip_sample_range": cfg.clip_sample_range,
        "prediction_type": cfg.prediction_type,
    }
    ddpm = DDPMScheduler(**common)
    ddim = DDIMScheduler(
        **common, set_alpha_to_one=cfg.set_alpha_to_one, timestep_spacing=cfg.timestep_spacing
    )
    ddim.set_timesteps(cfg.num_inference_steps)
    return ddpm, ddim


class ActionDecoder(nn.Module):
    """Conditional U-Net decoder with optional reasoning FiLM and per-embodiment heads."""

    def __init__(
        self,
        cfg: DecoderConfig,
        cond_dim: int,
        reasoning_dim: int | None,
        embodiments: tuple[EmbodimentConfig, ...],
    ):
        """Builds the U-Net, the optional injection module and one adapter set per robot.

        Args:
            cfg: decoder config.
            cond_dim: width of the pooled, projected action-token condition.
            reasoning_dim: LM width if reasoning injection is on, else None.
            embodiments: robots to create adapters for.
        """
        super().__init__()
        self.cfg = cfg
        # The attribute keeps its name for either denoiser (checkpoint keys, callers).
        if cfg.denoiser == "mlp":
            self.unet = ConditionalMLPDenoiser(
                cfg.latent_action_dim,
                cfg.horizon,
                cond_dim + cfg.state_embed_dim,
                cfg.diffusion_step_embed_dim,
                cfg.mlp_width,
                cfg.mlp_depth,
                cfg.cond_predict_scale,
            )
        else:
            self.unet = ConditionalUnet1D(
                cfg.latent_action_dim,
                cond_dim + cfg.state_embed_dim,
                cfg.diffusion_step_embed_dim,
                cfg.down_dims,
                cfg.kernel_size,
                cfg.n_groups,
                cfg.cond_predict_scale,
            )
        self.injection = None
        if reasoning_dim is not None:
            channels = [b.out_channels for b in self.unet.residual_blocks()]
            self.injection = ReasoningInjection(reasoning_dim, cfg.injection_hidden_dim, channels)
        self.embodiments = nn.ModuleDict(
            {e.name: EmbodimentIO(cfg, e.action_dim, e.state_dim) for e in embodiments}
        )
        self.train_scheduler, self.infer_scheduler = make_schedulers(cfg)

    def add_embodiment(self, name: str, action_dim: int, state_dim: int) -> None:
        """Adds freshly initialised adapters for a new robot; nothing else changes."""
        if name in self.embodiments:
            raise ValueError(f"embodiment {name!r} already exists")
        device = next(self.unet.parameters()).device
        self.embodiments[name] = EmbodimentIO(self.cfg, action_dim, state_dim).to(device)

    def _io(self, embodiment: str) -> EmbodimentIO:
        if embodiment not in self.embodiments:
            raise KeyError(f"unknown embodiment {embodiment!r}; known: {list(self.embodiments)}")
        return self.embodiments[embodiment]

    def condition(
        self,
        cond: torch.Tensor,
        state: torch.Tensor,
        reasoning: torch.Tensor | None,
        embodiment: str,
        shard: Shard = WHOLE,
    ) -> tuple[torch.Tensor, list | None]:
        """Everything that does not depend on the diffusion step, computed once per chunk.

        Args:
            cond: (B, cond_dim) projected action-token condition.
            state: (B, S) normalized robot state.
            reasoning: (B, d) reasoning embedding, or None (injection off or absent).
            embodiment: which adapters to use.
            shard: this process's part of a data-parallel batch (state dropout is drawn for
                the global batch; models/common/data_parallel.py).

        Returns:
            ``(global_cond, film)``: (B, cond_dim + state_embed_dim) and the per-block FiLM list
            (None without injection).
        """
        io = self._io(embodiment)
        state_embed = io.state_encoder(state)
        p = self.cfg.state_dropout
        if p >= 1.0:
            state_embed = torch.zeros_like(state_embed)
        elif p > 0.0 and self.training:
            draw = torch.rand(shard.rows(state_embed.shape[0]), 1, device=state_embed.device)
            keep = shard.local(draw) >= p
            state_embed = state_embed * keep.to(state_embed.dtype)
        global_cond = torch.cat([cond, state_embed], dim=-1)
        film = None
        if self.injection is not None and reasoning is not None:
            film = self.injection(reasoning)
        return global_cond, film

    def denoise(
        self,
        noisy: torch.Tensor,
        timestep: torch.Tensor,
        global_cond: torch.Tensor,
        film: list | None,
        embodiment: str,
        embeds: list | None = None,
    ) -> torch.Tensor:
        """U-Net prediction in the embodiment's action space: (B, H, D) -> (B, H, D); ``embeds``:
        this step's precomputed block condition embeddings (unet1d.block_embeddings)."""
        io = self._io(embodiment)
        return io.action_out(self.unet(io.action_in(noisy), timestep, global_cond, film, embeds))

    def predict(
        self,
        noisy: torch.Tensor,
        timestep: torch.Tensor,
        cond: torch.Tensor,
        state: torch.Tensor,
        reasoning: torch.Tensor | None,
        embodiment: str,
        shard: Shard = WHOLE,
    ) -> torch.Tensor:
        """Predicts the noise (epsilon) or clean chunk for a noisy action chunk.

        Args:
            noisy: (B, H, D) noisy normalized actions.
            timestep: (B,) long diffusion steps.
            cond, state, reasoning, embodiment, shard: as in :meth:`condition`.

        Returns:
            (B, H, D).
        """
        global_cond, film = self.condition(cond, state, reasoning, embodiment, shard)
        return self.denoise(noisy, timestep, global_cond, film, embodiment)

    def loss(
        self,
        actions: torch.Tensor,
        is_pad: torch.Tensor | None,
        cond: torch.Tensor,
        state: torch.Tensor,
        reasoning: torch.Tensor | None,
        embodiment: str,
        generator: torch.Generator | None = None,
        repeats: int = 1,
        shard: Shard = WHOLE,
    ) -> torch.Tensor:
        """Masked denoising loss L_diff.

        Args:
            actions: (B, H, D) normalized clean action chunk.
            is_pad: (B, H) bool, True where the chunk ran past the episode end; those steps
                contribute nothing. None means no padding.
            cond, state, reasoning, embodiment: as in :meth:`predict`.
            generator: RNG for the noise and timesteps.
            repeats: noise draws (and timesteps) per sample, as MAR's diffusion batch multiplier:
                the same expectation with less variance, for the price of the U-Net alone (the
                condition, i.e. the VLM pass, is computed once).
            shard: this process's part of a data-parallel batch: noise and timesteps are drawn
                for the global batch and the padded mean is taken over it
                (models/common/data_parallel.py).

        Returns:
            Scalar MSE averaged over unpadded (step, dim) entries (0 if all are padded).
        """
        if repeats > 1:
            rep = lambda x: None if x is None else x.repeat_interleave(repeats, 0)  # noqa: E731
            actions, is_pad, cond, state, reasoning = map(rep, (actions, is_pad, cond, state, reasoning))
        b = actions.shape[0]
        rows = shard.rows(b)
        noise = shard.local(torch.randn((rows, *actions.shape[1:]), generator=generator, device=actions.device))
        t = shard.local(torch.randint(
            0, self.cfg.num_train_timesteps, (rows,), generator=generator, device=actions.device
        ))
        noisy = self.train_scheduler.add_noise(actions.float(), noise, t)
        pred = self.predict(noisy, t, cond, state, reasoning, embodiment, shard)
        target = noise if self.cfg.prediction_type == "epsilon" else actions.float()
        err = F.mse_loss(pred.float(), target, reduction="none")  # (B, H, D)
        if is_pad is None:
            return err.mean()
        valid = (~is_pad.bool()).to(err.dtype)[:, :, None]
        if shard.world > 1:
            return shard.mean((err * valid).sum(), valid.sum() * err.shape[-1])
        return (err * valid).sum() / (valid.sum() * err.shape[-1]).clamp(min=1.0)

    @torch.no_grad()
    def sample(
        self,
        cond: torch.Tensor,
        state: torch.Tensor,
        reasoning: torch.Tensor | None,
        embodiment: str,
        generator: torch.Generator | None = None,
        num_inference_steps: int | None = None,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """DDIM sampling of a normalized action chunk.

        Args:
            cond, state, reasoning, embodiment: as in :meth:`predict`.
            generator: RNG for the initial noise (DDIM with eta = 0 adds none later).
            num_inference_steps: overrides the config's step count.
            noise: (B, H, D) initial noise, instead of drawing it.

        Returns:
            (B, H, D) float32 normalized actions.
        """
        io = self._io(embodiment)
        shape = (cond.shape[0], self.cfg.horizon, io.action_dim)
        x = (
            noise
            if noise is not None
            else torch.randn(shape, generator=generator, device=cond.device)
        )
        x = x.float()
        sched = self.infer_scheduler
        steps = num_inference_steps or self.cfg.num_inference_steps
        if sched.num_inference_steps != steps:
            sched.set_timesteps(steps)
        global_cond, film = self.condition(cond, state, reasoning, embodiment)
        # The blocks' step conditions do not depend on the sample: all steps' at once.
        embeds = block_embeddings(self.unet, sched.timesteps.to(device=cond.device, dtype=torch.long),
                                  global_cond)
        for t, e in zip(sched.timesteps, embeds, strict=True):
            out = self.denoise(x, None, global_cond, film, embodiment, e)
            x = sched.step(out.float(), int(t), x, generator=generator).prev_sample.float()
        return x
