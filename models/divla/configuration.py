"""Typed configs for DiVLA: the vision-language backbone, the action decoder and the whole model.

Configs are flat-ish dataclasses (lerobot style) validated in ``__post_init__``. Named sizes live in
``presets.py``.

JSON round trip: :func:`config_from_dict` at the end of this file, on ``common/config_io.py``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..common.config_io import ADDED_LATER, ConfigError, from_dict

BACKBONE_KINDS = ("builtin", "qwen2vl", "vision_only")
NORM_MODES = ("min_max", "mean_std")
VIT_STEMS = ("patch", "conv")
VISUAL_TOKEN_PATHS = ("resampler", "patches")
PREDICTION_TYPES = ("epsilon", "sample")
DENOISERS = ("unet", "mlp")
# Area fraction of the random crop that training's augmentation takes of each view; inference
# takes the centre crop of the same size (Diffusion Policy's CropRandomizer), so objects keep the
# scale the network was trained on.
TRAIN_CROP_AREA = 0.95


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ConfigError(msg)


@dataclass
class Qwen2VLArch:
    """Qwen2-VL architecture numbers, as in the released ``config.json`` files.

    Only used when ``BackboneConfig.kind == "qwen2vl"`` and no local ``qwen_path`` is given, in
    which case the network is built with random weights (tests, benchmarks).
    """

    hidden_size: int  # LM width; also the vision merger's output width.
    intermediate_size: int  # LM MLP width.
    num_hidden_layers: int
    num_attention_heads: int
    num_key_value_heads: int  # grouped-query attention.
    vocab_size: int
    tie_word_embeddings: bool  # True for 2B only.
    vision_depth: int = 32
    vision_embed_dim: int = 1280
    vision_num_heads: int = 16
    vision_mlp_ratio: int = 4
    patch_size: int = 14
    spatial_merge_size: int = 2  # 2x2 patches merge into one LM token.
    temporal_patch_size: int = 2  # a still image is repeated twice along time.
    rope_theta: float = 1_000_000.0
    mrope_section: tuple[int, ...] = (16, 24, 24)  # (t, h, w) halves of the rotary dims.
    rms_norm_eps: float = 1e-6
    max_position_embeddings: int = 32768
    image_token_id: int = 151655
    video_token_id: int = 151656
    vision_start_token_id: int = 151652
    vision_end_token_id: int = 151653

    def __post_init__(self):
        self.mrope_section = tuple(self.mrope_section)
        _check(
            self.hidden_size % self.num_attention_heads == 0,
            f"{self.hidden_size=} must be divisible by {self.num_attention_heads=}",
        )
        head_dim = self.hidden_size // self.num_attention_heads
        _check(
            sum(self.mrope_section) * 2 == head_dim,
            f"sum({self.mrope_section=}) * 2 must equal head_dim={head_dim}",
        )
        _check(
            self.num_attention_heads % self.num_key_value_heads == 0,
            f"{self.num_attention_heads=} must be a multiple of {self.num_key_value_heads=}",
        )
        _check(
            self.vision_embed_dim % self.vision_num_heads == 0,
            f"{self.vision_embed_dim=} must be divisible by {self.vision_num_heads=}",
        )
        special = (
            self.image_token_id,
            self.video_token_id,
            self.vision_start_token_id,
            self.vision_end_token_id,
        )
        _check(
            max(special) < self.vocab_size,
            f"special token ids {special} must be < {self.vocab_size=}",
        )


@dataclass
class BackboneConfig:
    """The vision-language backbone (paper §3.1).

    ``builtin`` is a small ViT + perceiver resampler + causal LM trained from scratch; ``qwen2vl``
    wraps transformers' Qwen2-VL with LoRA; ``vision_only`` is the Diffusion Policy baseline (image
    encoder, no LM, no reasoning).
    """

    kind: str = "builtin"  # one of BACKBONE_KINDS.
    # Images are resized to this square size inside the network (the policy accepts
    # DiVLAConfig.image_size). Tiny uses 96 px so a query fits a 2-core CPU budget.
    internal_image_size: int = 96
    # --- builtin ViT, shared across camera views (paper: one SigLIP applied to every view).
    # 16 px patches: 36 per view. With 12 px (64 per view) the ViT cost as much as the LM in a
    # CPU training step.
    vit_patch_size: int = 16
    # "patch": one linear projection per patch (ViT). "conv": stride-2 3x3 convs down to the
    # patch grid (Xiao et al. 2021), which gives the from-scratch ViT local features to start from.
    vit_stem: str = "patch"
    # With the conv stem: K spatial-softmax keypoints (one extra token per view) from the map one
    # stride finer than the patches, as in Diffusion Policy's encoder; 0 disables them.
    num_keypoints: int = 0
    vit_width: int = 128
    vit_depth: int = 3
    vit_heads: int = 2
    # --- perceiver resampler: learned queries cross-attend to each view's patches and give a
    # fixed number N of visual embeddings per view (paper §3.1: "a fixed number of N visual
    # embeddings through a Transformer").
    num_visual_tokens: int = 16
    resampler_depth: int = 1
    # "resampler" as above; "patches" skips it and hands every ViT patch token (projected to the
    # LM width) to the LM, so num_visual_tokens must equal the patch count. Vision pretraining
    # found the patches localize objects (top patch right in 55-70% of held-out views) while
    # the resampler's 16 tokens did not (10.8 cm median), so this keeps the spatial layout.
    visual_tokens: str = "resampler"
    # --- builtin causal LM (nanoGPT-like, pre-LN, learned absolute positions).
    lm_width: int = 256
    lm_depth: int = 4
    lm_heads: int = 4
    lm_max_seq_len: int = 256  # visual + text + action tokens must fit.
    mlp_ratio: int = 4
    dropout: float = 0.0
    # --- Qwen2-VL: a local directory with weights + processor, or None for random weights built
    # from ``qwen``. Hub ids are rejected: nothing is ever downloaded.
    qwen_path: str | None = None
    qwen: Qwen2VLArch | None = None
    lora_rank: int = 16
    lora_alpha: int = 32
    lora_dropout: float = 0.0
    lora_target_modules: tuple[str, ...] = (
        "q_proj",
        "k_proj",
        "v_proj",
        "o_proj",
        "gate_proj",
        "up_proj",
        "down_proj",
    )
    dtype: str = "float32"  # Qwen weights dtype ("bfloat16" on GPU); heads stay float32.

    def __post_init__(self):
        self.lora_target_modules = tuple(self.lora_target_modules)
        _check(self.kind in BACKBONE_KINDS, f"{self.kind=} must be one of {BACKBONE_KINDS}")
        _check(self.dtype in ("float32", "bfloat16", "float16"), f"{self.dtype=} is not supported")
        _check(0.0 <= self.dropout < 1.0, f"{self.dropout=} must be in [0, 1)")
        if self.kind == "qwen2vl":
            _check(
                self.qwen is not None or self.qwen_path is not None,
                "kind='qwen2vl' needs either qwen (architecture, random weights) or qwen_path "
                f"(local directory); got {self.qwen=}, {self.qwen_path=}",
            )
            factor = (
                28 if self.qwen is None else self.qwen.patch_size * self.qwen.spatial_merge_size
            )
            _check(
                self.internal_image_size % factor == 0,
                f"{self.internal_image_size=} must be a multiple of Qwen's patch*merge={factor}",
            )
            _check(self.lora_rank >= 0, f"{self.lora_rank=} must be >= 0 (0 disables LoRA)")
        else:
            _check(
                self.internal_image_size % self.vit_patch_size == 0,
                f"{self.internal_image_size=} must be divisible by {self.vit_patch_size=}",
            )
            _check(self.vit_stem in VIT_STEMS, f"{self.vit_stem=} must be one of {VIT_STEMS}")
            _check(self.num_keypoints >= 0, f"{self.num_keypoints=} must be >= 0")
            _check(
                self.vit_stem == "conv" or self.num_keypoints == 0,
                f"{self.num_keypoints=} needs vit_stem='conv' (got {self.vit_stem!r})",
            )
            _check(
                self.vit_stem == "patch"
                or (self.vit_patch_size >= 4 and self.vit_patch_size & (self.vit_patch_size - 1) == 0),
                f"vit_stem='conv' needs a power-of-two {self.vit_patch_size=} >= 4",
            )
            _check(
                self.vit_width % self.vit_heads == 0,
                f"{self.vit_width=} must be divisible by {self.vit_heads=}",
            )
            _check(
                self.lm_width % self.lm_heads == 0,
                f"{self.lm_width=} must be divisible by {self.lm_heads=}",
            )
            _check(self.num_visual_tokens >= 1, f"{self.num_visual_tokens=} must be >= 1")
            _check(
                self.visual_tokens in VISUAL_TOKEN_PATHS,
                f"{self.visual_tokens=} must be one of {VISUAL_TOKEN_PATHS}",
            )
            n_patch = (self.internal_image_size // self.vit_patch_size) ** 2 + (
                self.num_keypoints > 0
            )
            _check(
                self.visual_tokens != "patches" or self.num_visual_tokens == n_patch,
                f"visual_tokens='patches' passes every patch token on, so {self.num_visual_tokens=} "
                f"must be the patch count {n_patch} ({self.internal_image_size} px / "
                f"{self.vit_patch_size} px patches, squared{', + 1 keypoint token' if self.num_keypoints else ''})",
            )


@dataclass
class DecoderConfig:
    """The diffusion action decoder: Diffusion Policy's ConditionalUnet1D (paper §3.1)."""

    horizon: int = 16  # action chunk length H.
    latent_action_dim: int = 32  # shared U-Net channel width; embodiment adapters map to/from it.
    # Diffusion Policy uses (256, 512, 1024). On a CPU at batch 1 the U-Net is bound by per-op
    # overhead and slow small convolutions; (48, 96, 192) costs ~7 ms per DDIM step on one core.
    down_dims: tuple[int, ...] = (48, 96, 192)
    kernel_size: int = 5
    n_groups: int = 8  # GroupNorm groups.
    # "unet": Diffusion Policy's ConditionalUnet1D (down_dims, kernel_size, n_groups). "mlp": a
    # residual MLP over the flattened chunk (mlp_width, mlp_depth; models/divla/mlp_denoiser.py), ~4x
    # cheaper per CPU training step (`bench decoder`), for runs that need hundreds of epochs on a CPU.
    denoiser: str = "unet"
    mlp_width: int = 512
    mlp_depth: int = 4
    diffusion_step_embed_dim: int = 64
    cond_predict_scale: bool = True  # FiLM (scale and bias) from the global condition.
    state_embed_dim: int = 32  # per-embodiment state encoder output width.
    # Probability that a training sample's state embedding is zeroed (not in the paper). A policy
    # that reads the arm's pose off the state can imitate the demonstrations' motions without
    # looking (the copycat problem of behaviour cloning); dropping the state makes the condition
    # from the views carry them. At inference the state is used unless this is 1, in which case
    # the state never reaches the network.
    state_dropout: float = 0.0
    head_hidden_dim: int = 64  # per-embodiment output MLP hidden width.
    injection_hidden_dim: int = 64  # reasoning-injection trunk width.
    # Schedules (diffusers). Training: DDPM, 100 steps; inference: DDIM, 10 steps.
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "epsilon"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    # The last DDIM step goes to t = -1, whose alpha_cumprod is 1 with set_alpha_to_one. Keeping it
    # True (and the scheduler math in float32) avoids a degenerate final step.
    set_alpha_to_one: bool = True
    # "trailing" makes the first DDIM step t = 99, which matches the pure noise we start from;
    # "leading" (diffusers' default) would start at t = 90.
    timestep_spacing: str = "trailing"

    def __post_init__(self):
        self.down_dims = tuple(self.down_dims)
        _check(self.horizon >= 1, f"{self.horizon=} must be >= 1")
        _check(len(self.down_dims) >= 1, f"{self.down_dims=} must not be empty")
        n_down = len(self.down_dims) - 1
        _check(
            self.horizon % (2**n_down) == 0,
            f"{self.horizon=} must be divisible by 2**(len(down_dims)-1)={2**n_down} "
            f"({self.down_dims=})",
        )
        for d in (*self.down_dims, self.latent_action_dim):
            _check(
                d % self.n_groups == 0, f"channel width {d} must be divisible by {self.n_groups=}"
            )
        _check(self.kernel_size % 2 == 1, f"{self.kernel_size=} must be odd")
        _check(self.denoiser in DENOISERS, f"{self.denoiser=} must be one of {DENOISERS}")
        _check(self.mlp_width >= 1 and self.mlp_depth >= 1, f"{self.mlp_width=} and {self.mlp_depth=} must be >= 1")
        _check(
            1 <= self.num_inference_steps <= self.num_train_timesteps,
            f"{self.num_inference_steps=} must be in [1, {self.num_train_timesteps=}]",
        )
        _check(
            self.prediction_type in PREDICTION_TYPES,
            f"{self.prediction_type=} must be one of {PREDICTION_TYPES}",
        )
        _check(
            self.timestep_spacing in ("leading", "trailing", "linspace"),
            f"{self.timestep_spacing=} is not a diffusers spacing",
        )
        _check(self.clip_sample_range > 0, f"{self.clip_sample_range=} must be > 0")
        _check(0.0 <= self.state_dropout <= 1.0, f"{self.state_dropout=} must be in [0, 1]")


ACTION_FRAMES = ("absolute", "relative")


@dataclass
class EmbodimentConfig:
    """One robot: its action and state widths (paper §3.1: one output MLP per embodiment)."""

    name: str
    action_dim: int
    state_dim: int
    # "relative": the head predicts each chunk step minus the measured state at the query (the
    # pi0 / UMI convention), so holding still is 0 and precision near the current pose does not
    # hinge on the width of the whole workspace's normalized range. Needs action_dim == state_dim.
    action_frame: str = "absolute"

    def __post_init__(self):
        _check(bool(self.name), f"{self.name=} must be non-empty")
        _check(self.action_dim >= 1, f"{self.action_dim=} must be >= 1")
        _check(self.state_dim >= 1, f"{self.state_dim=} must be >= 1")
        _check(self.action_frame in ACTION_FRAMES,
               f"{self.action_frame=} must be one of {ACTION_FRAMES}")
        _check(self.action_frame == "absolute" or self.action_dim == self.state_dim,
               f"embodiment {self.name!r}: action_frame='relative' needs action_dim == state_dim, "
               f"got {self.action_dim} and {self.state_dim}")


def _default_embodiments() -> tuple[EmbodimentConfig, ...]:
    return (
        EmbodimentConfig("franka", action_dim=8, state_dim=8),  # 7 joints + gripper width.
        EmbodimentConfig("bimanual", action_dim=14, state_dim=14),  # 2 x (6 joints + gripper).
    )


@dataclass
class DiVLAConfig:
    """The whole DiVLA model, and its baselines (a different backbone kind or injection off)."""

    name: str = "tiny"
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    embodiments: tuple[EmbodimentConfig, ...] = field(default_factory=_default_embodiments)
    camera_names: tuple[str, ...] = ("front", "side", "wrist")
    image_size: int = 224  # square input size the policy accepts from every camera.
    num_action_tokens: int = 8  # K learnable action tokens appended after the reasoning.
    projection_dim: int = 64  # per-token width after the 2-layer MLP projection.
    cond_pooling: str = "flatten"  # "flatten" (K*projection_dim) or "mean" (projection_dim).
    reasoning_injection: bool = True  # FiLM from the end-of-reasoning embedding (Table 8 ablation).
    ntp_weight: float = 10.0  # alpha in L = L_diff + alpha * L_ntp (paper §3.2).
    max_text_len: int = 96  # instruction + reasoning tokens, incl. specials.
    max_reasoning_tokens: int = 32  # greedy-generation cap.
    n_action_steps: int = 8  # of the H predicted steps, how many the robot executes per query.
    action_norm: str = "min_max"  # actions to [-1, 1], which matches clip_sample.
    state_norm: str = "min_max"
    # Action statistics per chunk step (H x D of them) instead of per joint (D), not in the paper.
    # In the relative frame a chunk's first step moves millimetres and its last tens of
    # centimetres; one scale for all makes the executed first steps as coarse as the last.
    action_norm_per_step: bool = False
    # Centre crop (area fraction) of every view at inference, resized back; 1 = none. Training
    # sets it to the area of its random crop (TRAIN_CROP_AREA), or 1 without augmentation.
    eval_crop_area: float = 1.0
    # Weight of an auxiliary loss, not in the paper (0 = the paper's L): an MLP on the decoder's
    # condition regresses the joint targets at the end of the current subtask (the last tick of
    # the reasoning label), which for "grabbing X" is the pose above X. It supervises where the
    # chosen object is directly, which the diffusion loss teaches only through noisy chunks.
    subgoal_weight: float = 0.0

    def __post_init__(self):
        self.embodiments = tuple(
            EmbodimentConfig(**e) if isinstance(e, dict) else e for e in self.embodiments
        )
        self.camera_names = tuple(self.camera_names)
        names = [e.name for e in self.embodiments]
        _check(len(names) >= 1, f"{self.embodiments=} must not be empty")
        _check(len(set(names)) == len(names), f"embodiment names must be unique, got {names}")
        _check(len(self.camera_names) >= 1, f"{self.camera_names=} must not be empty")
        _check(
            len(set(self.camera_names)) == len(self.camera_names),
            f"{self.camera_names=} must be unique",
        )
        _check(self.image_size >= 8, f"{self.image_size=} must be >= 8")
        _check(self.num_action_tokens >= 1, f"{self.num_action_tokens=} must be >= 1")
        _check(self.cond_pooling in ("flatten", "mean"), f"{self.cond_pooling=} is not known")
        _check(self.ntp_weight >= 0, f"{self.ntp_weight=} must be >= 0")
        _check(
            1 <= self.n_action_steps <= self.decoder.horizon,
            f"{self.n_action_steps=} must be in [1, {self.decoder.horizon=}]",
        )
        _check(self.action_norm in NORM_MODES, f"{self.action_norm=} must be one of {NORM_MODES}")
        _check(self.state_norm in NORM_MODES, f"{self.state_norm=} must be one of {NORM_MODES}")
        if self.action_norm == "mean_std" and self.decoder.clip_sample:
            _check(
                self.decoder.clip_sample_range >= 3.0,
                f"{self.action_norm=} with clip_sample needs clip_sample_range >= 3, got "
                f"{self.decoder.clip_sample_range=}",
            )
        _check(self.subgoal_weight >= 0, f"{self.subgoal_weight=} must be >= 0")
        _check(not (self.action_norm_per_step and self.subgoal_weight > 0),
               "action_norm_per_step has no statistics for the subgoal head's single step; "
               "set subgoal_weight to 0 or action_norm_per_step to False")
        _check(0 < self.eval_crop_area <= 1, f"{self.eval_crop_area=} must be in (0, 1]")
        _check(self.max_reasoning_tokens >= 1, f"{self.max_reasoning_tokens=} must be >= 1")
        _check(self.max_text_len >= 4, f"{self.max_text_len=} must be >= 4")
        if self.backbone.kind == "builtin":
            n_seq = (
                len(self.camera_names) * self.backbone.num_visual_tokens
                + self.max_text_len
                + self.max_reasoning_tokens
                + self.num_action_tokens
                + 1
            )
            _check(
                n_seq <= self.backbone.lm_max_seq_len,
                f"views*N + max_text_len + max_reasoning_tokens + K + 1 = {n_seq} exceeds "
                f"{self.backbone.lm_max_seq_len=}",
            )

    @property
    def has_lm(self) -> bool:
        """Whether the model has a language model (and so reasoning and L_ntp)."""
        return self.backbone.kind != "vision_only"

    def embodiment(self, name: str) -> EmbodimentConfig:
        """Returns the embodiment called ``name``; raises KeyError listing the known ones."""
        for e in self.embodiments:
            if e.name == name:
                return e
        raise KeyError(f"unknown embodiment {name!r}; known: {[e.name for e in self.embodiments]}")


# Keys added after checkpoints were shipped, with the value those checkpoints were trained with:
# a missing one means "the old behaviour", not whatever the dataclass default is today.
ADDED_LATER.update({
    (EmbodimentConfig, "action_frame"): "absolute",
    (BackboneConfig, "vit_stem"): "patch",
    (BackboneConfig, "num_keypoints"): 0,
    (BackboneConfig, "visual_tokens"): "resampler",
    # Checkpoints from before the eval crop keep their uncropped inference (and reported numbers).
    (DiVLAConfig, "eval_crop_area"): 1.0,
    (DiVLAConfig, "subgoal_weight"): 0.0,
    (DecoderConfig, "state_dropout"): 0.0,
    (DecoderConfig, "denoiser"): "unet",
    (DecoderConfig, "mlp_width"): 512,
    (DecoderConfig, "mlp_depth"): 4,
    (DiVLAConfig, "action_norm_per_step"): False,
})


def config_from_dict(data: dict[str, Any]) -> DiVLAConfig:
    """Builds a :class:`DiVLAConfig` from :func:`config_to_dict` output; strict about keys."""
    return from_dict(DiVLAConfig, data, "")
