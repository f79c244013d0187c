"""Typed configs of the slot policies: :class:`PrivilegedConfig` (the MLP over object slots) and
its :class:`ObjectLMConfig` (DiVLA's LM over object tokens, ``baselines/object_divla.py``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..common.config_io import ADDED_LATER, ConfigError
from ..divla.configuration import DecoderConfig, EmbodimentConfig
from .slots import OBJECT_FEATURES
from .tcp import TCP_DIM

SLOT_ORDERS = ("identity", "nearest")
ACTION_SPACES = ("joint", "tcp")
POINTER_VALUES = ("token", "geometry", "geometry_feature", "geometry_yaw")  # ObjectLMConfig.pointer_values


@dataclass
class ObjectLMConfig:
    """The LM of models.baselines.object_divla.ObjectDiVLA (PrivilegedConfig.lm; None: the MLP encoder)."""

    # Sized for a CPU step of ~0.15 s at batch 256 (a 128-wide, 4-layer LM with 4x MLPs: 0.4 s).
    width: int = 96
    layers: int = 3
    heads: int = 4
    mlp_ratio: int = 2
    num_action_tokens: int = 4
    reasoning_injection: bool = True
    ntp_weight: float = 10.0  # alpha of the paper
    max_text_len: int = 32
    max_reasoning_tokens: int = 16
    max_positions: int = 96
    # The normalized robot state (tool pose, gripper width) in the prefix. The image
    # DiVLA sees the gripper; object tokens do not, and without it the LM cannot tell "grabbing"
    # from "placing" (it said "placing" beside an open, empty gripper in closed loop).
    state_token: bool = True
    # The decoder also reads the slots, through the privileged policy's MLP encoder, its output
    # added to the action tokens' condition. A departure from the paper (its decoder sees the
    # objects only through the action tokens): without it the LM-conditioned decoder reached
    # 6-8 cm from the goal object in closed loop where the MLP over the same slots reached 2 cm.
    slot_skip: bool = False
    # With image tokens: a pointer skip (a departure from the paper, like slot_skip). From the
    # action tokens' final states the model forms one query per camera, attends over that
    # camera's image tokens (softmax over its K tokens), and an MLP over the V attended tokens
    # (with their Fourier features) adds to the decoder's condition. The LM names the object and
    # the action tokens carry it; the pointer hands the decoder where that object is in each view,
    # and it does not depend on the order of the tokens within a view.
    token_pointer: bool = False
    # What the pointer hands on from each attended token: "token", all of it (its Fourier
    # features too); "geometry", only its (u, v) and score. The choice (the attention's keys)
    # reads whole tokens either way. A probe on cached tokens (docs/experiments/pixel_divla.md,
    # "Where the closed-loop miss comes from") read an object's table xy to 1.2-1.7 cm from
    # attended geometry and to 3.2-4.7 cm from attended whole tokens, which the MLP memorises.
    # "geometry_feature": the (u, v, score) and the encoder's feature (without the category
    # scores and Fourier features), which carries the object's yaw in the view (the encoder's
    # rotation head reads it): with the attention taught where to look (pointer_target_weight),
    # the geometry-only pointer closed within 1.5 cm of objects but at the wrong grasp yaw.
    # "geometry_yaw": the (u, v, score) and two numbers a linear map (shared by the views) makes
    # of each token's encoder feature and view, taught by pointer_yaw_weight to be the object's
    # double-angle yaw in that view (cos 2d, sin 2d): a ridge probe decoded it to 9 deg median
    # on held-out views, where the whole feature (16 numbers) let the MLP memorise.
    pointer_values: str = "token"
    # With token_pointer and PrivilegedConfig.subgoal_weight > 0: the training-only subgoal head
    # reads the pointer's attended values and the state instead of the decoder's condition, so
    # its loss teaches the attention to pick the tokens that say where the grasp is (the pointer,
    # trained through the diffusion loss alone, attended to a detection of the phrase's category
    # in 8-40% of held-out views).
    pointer_subgoal: bool = False
    # With token_pointer: the weight of a training-only cross-entropy on the pointer's attention
    # (0: none). Its target in each view is the image token that detects the object the phrase's
    # grasp ends at (training/category_encoder.py pointer_targets, from the recorded poses); the
    # trainer's ``pointer_target`` (B, V), -1 where no token does. Through the diffusion loss alone
    # the pointer looked at the phrase's category in 8-43% of held-out views; a probe whose
    # attention was taught where to look read the object's position to 1.2-2.0 cm.
    pointer_target_weight: float = 0.0
    # With pointer_values "geometry_yaw": the weight of a training-only squared error between the
    # yaw map of each labelled token (the pointer target's) and the object's double-angle yaw in
    # that view, from the recorded poses (the trainer's ``pointer_yaw`` (B, V, 2)). 0: the map
    # learns only through the diffusion loss.
    pointer_yaw_weight: float = 0.0

    def __post_init__(self):
        if self.width % self.heads:
            raise ConfigError(f"lm.width ({self.width}) must be a multiple of lm.heads ({self.heads})")
        if min(self.layers, self.num_action_tokens, self.max_text_len, self.max_reasoning_tokens) < 1:
            raise ConfigError(f"lm.layers, num_action_tokens, max_text_len and max_reasoning_tokens must be "
                              f">= 1, got {self}")
        if self.ntp_weight < 0:
            raise ConfigError(f"lm.ntp_weight must be >= 0, got {self.ntp_weight}")
        if self.pointer_values not in POINTER_VALUES:
            raise ConfigError(f"lm.pointer_values must be one of {POINTER_VALUES}, got {self.pointer_values!r}")
        if not self.pointer_target_weight >= 0:
            raise ConfigError(f"lm.pointer_target_weight must be >= 0, got {self.pointer_target_weight}")
        if not self.pointer_yaw_weight >= 0:
            raise ConfigError(f"lm.pointer_yaw_weight must be >= 0, got {self.pointer_yaw_weight}")
        if self.pointer_yaw_weight > 0 and self.pointer_values != "geometry_yaw":
            raise ConfigError("lm.pointer_yaw_weight teaches the pointer's yaw map: it needs "
                              f"lm.pointer_values 'geometry_yaw', got {self.pointer_values!r}")


@dataclass
class PrivilegedConfig:
    """The privileged policy: which identities it observes, its encoder and its decoder."""

    identities: tuple[str, ...]
    embodiment: EmbodimentConfig = field(
        default_factory=lambda: EmbodimentConfig("franka", 8, 8, action_frame="relative"))
    decoder: DecoderConfig = field(default_factory=lambda: DecoderConfig(prediction_type="sample"))
    hidden_dim: int = 256
    cond_dim: int = 128
    n_action_steps: int = 8
    action_norm: str = "min_max"
    state_norm: str = "min_max"
    # Statistics per chunk step (H x D of them) instead of per joint (D). A relative chunk's first
    # step moves millimetres and its last tens of centimetres; one scale for all makes the first
    # steps as coarse as the last (a normalized error of 0.05 is then ~4 cm at the tool).
    action_norm_per_step: bool = False
    # Joint velocities in the observation, divided by these (per joint, e.g. their std in the
    # data), or None for none. The commanded targets lead the measured joints by an amount that
    # depends on how fast they move, which the positions alone do not say (Diffusion Policy sees
    # two observation steps for the same reason).
    velocity_scale: tuple[float, ...] | None = None
    # How the encoder sees the slots. "identity": one input block per identity, in `identities`
    # order. "nearest": the `max_objects` present objects nearest the tool, nearest first, each
    # with its identity as a one-hot. With ~100 demonstrations the identity layout lets the
    # network key each episode by which objects it holds and barely follow where they are (a
    # 5 cm shift of the object moves the approach ~1 cm); nearest-first puts the object being
    # reached (the expert's "nearest" order) in the same block in every episode, so one set of
    # weights learns the geometry from every grasp (the shift then moves it ~4 cm).
    slot_order: str = "identity"
    max_objects: int = 4
    # What the chunk's rows are. "joint": joint targets (DiVLA's). "tcp": tool poses
    # (:func:`tcp_vector`: xyz, 6D rotation, gripper width), the state being the current one, which
    # the caller turns into joint targets by IK. A grasp needs the fingers within millimetres of
    # the table; in joint space that is ~0.01 rad on the shoulder, a fraction of a percent of the
    # normalized range, while in tool space it is one coordinate.
    action_space: str = "joint"
    # A world box (x_lo, y_lo, z_lo, x_hi, y_hi, z_hi) in which objects read as absent, or None.
    # Sorting's box: an object lying in it is done, but nearest-first it is the slot nearest the
    # tool right after its release, so the policy would have to learn to skip its first slot
    # exactly when it must choose the next object (privileged --hide-sorted).
    absent_region: tuple[float, ...] | None = None
    # DiVLA's LM over object tokens instead of the MLP encoder (models/baselines/object_divla.py), or None.
    lm: ObjectLMConfig | None = None
    # (views, tokens per view, token width) of a frozen vision encoder's image tokens
    # (models/perception/category_encoder.py), observed instead of object slots: with ``lm`` the
    # pixel DiVLA (models/baselines/pixel_divla.py), without it Diffusion Policy over the flattened tokens.
    # ``identities`` then name the encoder's categories.
    image_tokens: tuple[int, int, int] | None = None
    # Fourier features of each image token's (u, v): sin and cos of 2^j * pi * u for j < this many
    # bands, appended to the token (0: the raw coordinates only). A linear layer over a raw [0, 1]
    # coordinate cannot resolve the centimetres a grasp needs (NeRF's and DETR's reason for
    # positional encodings); the pixel DiVLA's first chunk from the home pose missed by ~8 cm.
    token_fourier: int = 0
    # An auxiliary, training-only head (not in the paper; the image DiVLA's subgoal head): from the
    # decoder's condition it regresses the tool pose at the end of the current phrase (where the
    # grasp closes, or where the object is let go), in the action frame and its normalization, with
    # this weight on its MSE. 0: none. It is never read at run time.
    subgoal_weight: float = 0.0

    def __post_init__(self):
        self.identities = tuple(self.identities)
        if self.slot_order not in SLOT_ORDERS:
            raise ConfigError(f"slot_order must be one of {SLOT_ORDERS}, got {self.slot_order!r}")
        if self.action_space not in ACTION_SPACES:
            raise ConfigError(f"action_space must be one of {ACTION_SPACES}, got {self.action_space!r}")
        if self.action_space == "tcp" and not (self.embodiment.action_dim == self.embodiment.state_dim == TCP_DIM):
            raise ConfigError(f"action_space 'tcp' needs an embodiment with action_dim = state_dim = {TCP_DIM}, "
                              f"got {self.embodiment}")
        if self.absent_region is not None:
            self.absent_region = tuple(float(v) for v in self.absent_region)
            r = self.absent_region
            if len(r) != 6 or not all(lo < hi for lo, hi in zip(r[:3], r[3:])):
                raise ConfigError(f"absent_region must be (x_lo, y_lo, z_lo, x_hi, y_hi, z_hi) with "
                                  f"lo < hi, got {r}")
        if self.image_tokens is not None:
            self.image_tokens = tuple(int(v) for v in self.image_tokens)
            if len(self.image_tokens) != 3 or min(self.image_tokens) < 1:
                raise ConfigError(f"image_tokens must be (views, tokens per view, token width), each >= 1, "
                                  f"got {self.image_tokens}")
        if self.token_fourier < 0 or (self.token_fourier and self.image_tokens is None):
            raise ConfigError(f"token_fourier must be >= 0 and applies to image tokens only, got "
                              f"{self.token_fourier} with image_tokens={self.image_tokens}")
        if self.lm is not None and self.lm.token_pointer and self.image_tokens is None:
            raise ConfigError("lm.token_pointer attends over image tokens: it needs image_tokens")
        if self.lm is not None and self.lm.pointer_target_weight > 0 and not self.lm.token_pointer:
            raise ConfigError("lm.pointer_target_weight supervises the pointer's attention: it needs lm.token_pointer")
        if self.lm is not None and self.lm.pointer_subgoal and not (self.lm.token_pointer and self.subgoal_weight > 0):
            raise ConfigError("lm.pointer_subgoal feeds the subgoal head from the pointer: it needs "
                              "lm.token_pointer and subgoal_weight > 0")
        if not self.subgoal_weight >= 0:
            raise ConfigError(f"subgoal_weight must be >= 0, got {self.subgoal_weight}")
        if self.subgoal_weight > 0 and self.action_norm_per_step:
            raise ConfigError("action_norm_per_step has no statistics for the subgoal head's single row; "
                              "set subgoal_weight to 0 or action_norm_per_step to False")
        if self.max_objects < 1:
            raise ConfigError(f"max_objects must be >= 1, got {self.max_objects}")
        if self.velocity_scale is not None:
            self.velocity_scale = tuple(float(v) for v in self.velocity_scale)
            # Joint velocities: as many as the state has joints (with tool-pose states, the robot's).
            n_joints = self.embodiment.state_dim if self.action_space == "joint" else len(self.velocity_scale)
            if len(self.velocity_scale) != n_joints or min(self.velocity_scale) <= 0:
                raise ConfigError(f"velocity_scale needs {n_joints} positive entries, "
                                  f"got {self.velocity_scale}")
        if not self.identities or len(set(self.identities)) != len(self.identities):
            raise ConfigError(f"identities must be non-empty and distinct, got {self.identities}")
        if not 1 <= self.n_action_steps <= self.decoder.horizon:
            raise ConfigError(f"{self.n_action_steps=} must be in [1, horizon={self.decoder.horizon}]")

    @property
    def obs_dim(self) -> int:
        """Width of the observation vector the policy is given (identity slots or image tokens,
        then velocities)."""
        if self.image_tokens is not None:
            v, k, d = self.image_tokens
            return v * k * d + self._extra
        return len(self.identities) * OBJECT_FEATURES + self._extra

    @property
    def encoder_dim(self) -> int:
        """Width of what the encoder reads, after :func:`order_slots`."""
        if self.image_tokens is not None:
            v, k, _ = self.image_tokens
            return self.obs_dim + v * k * 4 * self.token_fourier
        if self.slot_order == "identity":
            return self.obs_dim
        n = len(self.identities)
        return min(self.max_objects, n) * (OBJECT_FEATURES + n) + self._extra

    @property
    def _extra(self) -> int:
        return 0 if self.velocity_scale is None else len(self.velocity_scale)


# Checkpoints from before the nearest-first slots had the identity layout.
ADDED_LATER.update({(PrivilegedConfig, "slot_order"): "identity", (PrivilegedConfig, "max_objects"): 4,
                     (PrivilegedConfig, "action_space"): "joint", (PrivilegedConfig, "absent_region"): None,
                     (PrivilegedConfig, "lm"): None, (PrivilegedConfig, "image_tokens"): None,
                     (PrivilegedConfig, "token_fourier"): 0, (PrivilegedConfig, "subgoal_weight"): 0.0,
                     (ObjectLMConfig, "state_token"): False, (ObjectLMConfig, "slot_skip"): False,
                     (ObjectLMConfig, "token_pointer"): False, (ObjectLMConfig, "pointer_values"): "token",
                     (ObjectLMConfig, "pointer_subgoal"): False, (ObjectLMConfig, "pointer_target_weight"): 0.0,
                     (ObjectLMConfig, "pointer_yaw_weight"): 0.0})
