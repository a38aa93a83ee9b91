"""NoMaD (Sridhar et al. 2023) as published in robodhruv/visualnav-transformer ``nomad.yaml``.

Module and parameter names match the official code exactly, so an official ``nomad.pth`` loads with strict key
checks (:func:`load_checkpoint`), and our own state dicts have the official layout.

Layout: ``NoMaD(vision_encoder=NoMaDViNT, noise_pred_net=ConditionalUnet1D, dist_pred_net=DenseNetwork)`` with
``NoMaD.forward(func_name, **kw)`` dispatching to the three parts.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import torch
from torch import nn

from pipeline.vnm.diffusion import ACTION_MAX, ACTION_MIN
from pipeline.vnm.efficientnet import EfficientNet
from pipeline.vnm.errors import CheckpointError, InputShapeError, VnmConfigError
from pipeline.vnm.frozen import CorrTokenHead, FrozenLite0Trunk, GoalTokenHead, ObsTokenHead
from pipeline.vnm.unet1d import ConditionalUnet1D

ENCODERS = ("efficientnet", "lite0-frozen")


@dataclass(frozen=True)
class NomadConfig:
    """Model hyper-parameters; the defaults are the published ``nomad.yaml``.

    Attributes:
        context_size: past frames besides the current one (obs input has 3 * (context_size + 1) channels).
        encoding_size: token size (``encoding_size``).
        image_size: (width, height) of the network input.
        enc_width_coefficient: EfficientNet width multiplier (1.0 = B0).
        enc_depth_coefficient: EfficientNet depth multiplier (1.0 = B0).
        enc_num_classes: size of the unused EfficientNet ``_fc`` head (1000 in the official checkpoint).
        enc_dropout: dropout on pooled encoder features.
        enc_drop_connect: EfficientNet stochastic-depth rate.
        mha_num_attention_heads: transformer heads.
        mha_num_attention_layers: transformer layers.
        mha_ff_dim_factor: feed-forward width = factor * encoding_size.
        transformer_dropout: dropout inside the transformer layers.
        down_dims: ConditionalUnet1D down-path channels.
        diffusion_step_embed_dim: step embedding size of the U-Net.
        unet_kernel_size: U-Net conv kernel.
        unet_n_groups: U-Net GroupNorm groups.
        len_traj_pred: predicted waypoints.
        num_diffusion_iters: DDPM steps.
        encoder: ``"efficientnet"`` (published: two trainable EfficientNets, official key layout) or
            ``"lite0-frozen"`` (our CPU configuration: a frozen ImageNet EfficientNet-Lite0 trunk, cut after
            block ``feature_block``, with small trainable token heads; see :class:`FrozenLite0Trunk`).
        feature_block: last Lite0 block of the frozen trunk (``encoder="lite0-frozen"``).
        goal_corr: frozen encoder only: the goal token also sums a correlation volume of the current frame's and
            the goal's features (:class:`~pipeline.vnm.frozen.CorrTokenHead`, keys ``goal_corr_encoder.*``).
        action_min: per-axis (x, y) lower bound of the waypoint deltas (spacing units) that the diffusion maps to
            -1 (:func:`~pipeline.vnm.diffusion.normalize_deltas`); NoMaD's by default.
        action_max: the upper bound, mapped to +1.
    """

    context_size: int = 3
    encoding_size: int = 256
    image_size: tuple[int, int] = (96, 96)
    enc_width_coefficient: float = 1.0
    enc_depth_coefficient: float = 1.0
    enc_num_classes: int = 1000
    enc_dropout: float = 0.2
    enc_drop_connect: float = 0.2
    mha_num_attention_heads: int = 4
    mha_num_attention_layers: int = 4
    mha_ff_dim_factor: int = 4
    transformer_dropout: float = 0.1
    down_dims: tuple[int, ...] = (64, 128, 256)
    diffusion_step_embed_dim: int = 256
    unet_kernel_size: int = 3
    unet_n_groups: int = 8
    len_traj_pred: int = 8
    num_diffusion_iters: int = 10
    encoder: str = "efficientnet"
    feature_block: int = 10
    goal_corr: bool = False
    action_min: tuple[float, float] = ACTION_MIN
    action_max: tuple[float, float] = ACTION_MAX

    def __post_init__(self) -> None:
        """Validate field values.

        Raises:
            VnmConfigError: a field is out of range (named in the message).
        """
        if self.context_size < 0:
            raise VnmConfigError(f"context_size must be >= 0, got {self.context_size}")
        if self.encoding_size % self.mha_num_attention_heads:
            raise VnmConfigError("encoding_size must be divisible by mha_num_attention_heads")
        if self.encoding_size < 16:
            raise VnmConfigError(f"encoding_size must be >= 16, got {self.encoding_size}")
        if len(self.image_size) != 2 or min(self.image_size) < 32:
            raise VnmConfigError(f"image_size must be (w, h) with both >= 32, got {self.image_size}")
        if self.len_traj_pred % (2 ** (len(self.down_dims) - 1)):
            raise VnmConfigError("len_traj_pred must be divisible by 2^(len(down_dims) - 1)")
        if any(d % self.unet_n_groups for d in self.down_dims):
            raise VnmConfigError("down_dims must be multiples of unet_n_groups")
        if self.num_diffusion_iters < 1:
            raise VnmConfigError("num_diffusion_iters must be >= 1")
        if self.encoder not in ENCODERS:
            raise VnmConfigError(f"encoder must be one of {ENCODERS}, got {self.encoder!r}")
        if not 0 <= self.feature_block <= 15:
            raise VnmConfigError(f"feature_block must be in [0, 15], got {self.feature_block}")
        if self.goal_corr and self.encoder != "lite0-frozen":
            raise VnmConfigError("goal_corr needs encoder='lite0-frozen'")
        if len(self.action_min) != 2 or len(self.action_max) != 2 or not all(
                lo < hi for lo, hi in zip(self.action_min, self.action_max, strict=True)):
            raise VnmConfigError(f"action_min {self.action_min} must be below action_max {self.action_max} "
                                 "on both axes")

    @staticmethod
    def small() -> NomadConfig:
        """A CPU-trainable configuration with the same key naming scheme (~2.9M parameters, 64x64)."""
        return NomadConfig(
            encoding_size=128,
            image_size=(64, 64),
            enc_width_coefficient=0.5,
            enc_depth_coefficient=0.34,
            enc_num_classes=8,
            mha_num_attention_layers=2,
            down_dims=(32, 64, 128),
            diffusion_step_embed_dim=64,
        )

    @staticmethod
    def lite() -> NomadConfig:
        """The frozen-feature CPU configuration: Lite0 trunk (block 10, 112x64 input -> 112x4x7 features),
        128-d tokens, 4 transformer layers (~1.6M trainable parameters). Features of a frame are computed once
        and cached in training, so it trains ~10x faster than :meth:`small` on a CPU."""
        return NomadConfig(
            encoding_size=128,
            image_size=(112, 64),
            enc_num_classes=8,
            down_dims=(32, 64, 128),
            diffusion_step_embed_dim=64,
            encoder="lite0-frozen",
        )

    @staticmethod
    def lite_fine() -> NomadConfig:
        """:meth:`lite` cut after block 4 instead of 10: 40x8x14 trunk features (twice the spatial resolution,
        each cell ~9 deg of the 120 deg view instead of ~17 deg) for finer waypoints, at the same token size."""
        return replace(NomadConfig.lite(), feature_block=4)

    @staticmethod
    def lite_corr() -> NomadConfig:
        """:meth:`lite` whose goal token also reads the correlation volume of the current frame's and the goal's
        features (where the goal's content sits in the view): a goal encoder that generalises across scenes
        (``tools/probe_encoder.py``)."""
        return replace(NomadConfig.lite(), goal_corr=True)

    @property
    def frozen_features(self) -> bool:
        """True for the frozen-trunk encoder (inputs may be images or cached trunk features)."""
        return self.encoder == "lite0-frozen"

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> NomadConfig:
        """Inverse of :meth:`to_dict`.

        Raises:
            VnmConfigError: unknown field names.
        """
        known = {f.name for f in fields(NomadConfig)}
        unknown = set(d) - known
        if unknown:
            raise VnmConfigError(f"NomadConfig: unknown fields {sorted(unknown)}")
        kw: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return NomadConfig(**kw)


class PositionalEncoding(nn.Module):
    """Fixed sinusoidal positions added to the tokens (buffer ``pos_enc`` (1, max_seq_len, d_model))."""

    def __init__(self, d_model: int, max_seq_len: int) -> None:
        """Args:
        d_model: token size.
        max_seq_len: number of tokens (context_size + 2).
        """
        super().__init__()
        pe = torch.zeros(max_seq_len, d_model)
        pos = torch.arange(0, max_seq_len, dtype=torch.float).unsqueeze(1)
        div = torch.exp(torch.arange(0, d_model, 2).float() * (-math.log(10000.0) / d_model))
        pe[:, 0::2] = torch.sin(pos * div)
        pe[:, 1::2] = torch.cos(pos * div)
        self.register_buffer("pos_enc", pe.unsqueeze(0))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, D) -> (B, N, D) with positions added."""
        pos: torch.Tensor = self.pos_enc  # type: ignore[assignment]
        return x + pos[:, : x.size(1), :]


class NoMaDViNT(nn.Module):
    """NoMaD's vision encoder: obs encoder, obs+goal encoder, goal-maskable transformer, masked avg pool."""

    def __init__(self, cfg: NomadConfig) -> None:
        """Args:
        cfg: model configuration.
        """
        super().__init__()
        self.context_size = cfg.context_size
        self.obs_encoding_size = cfg.encoding_size
        self.goal_encoding_size = cfg.encoding_size
        self.frozen = cfg.frozen_features
        self.trunk: FrozenLite0Trunk | None = None
        self.feature_shape: tuple[int, int, int] = (3, cfg.image_size[1], cfg.image_size[0])
        if self.frozen:
            self.trunk = FrozenLite0Trunk(cfg.image_size, cfg.feature_block)
            self.feature_shape = self.trunk.feature_shape
            self.obs_encoder: Any = ObsTokenHead(self.feature_shape, cfg.encoding_size)
            self.goal_encoder: Any = GoalTokenHead(self.feature_shape, cfg.encoding_size)
            self.goal_corr_encoder: CorrTokenHead | None = (
                CorrTokenHead(self.feature_shape, cfg.encoding_size) if cfg.goal_corr else None)
        else:
            enc_kw = dict(
                width_coefficient=cfg.enc_width_coefficient,
                depth_coefficient=cfg.enc_depth_coefficient,
                num_classes=cfg.enc_num_classes,
                dropout_rate=cfg.enc_dropout,
                drop_connect_rate=cfg.enc_drop_connect,
            )
            self.obs_encoder = EfficientNet(in_channels=3, **enc_kw)  # type: ignore[arg-type]
            n_feat = self.obs_encoder.out_features
            self.compress_obs_enc = nn.Linear(n_feat, cfg.encoding_size)
            self.goal_encoder = EfficientNet(in_channels=6, **enc_kw)  # type: ignore[arg-type]
            self.compress_goal_enc = nn.Linear(n_feat, cfg.encoding_size)
        n_tok = cfg.context_size + 2
        self.positional_encoding = PositionalEncoding(cfg.encoding_size, max_seq_len=n_tok)
        self.sa_layer = nn.TransformerEncoderLayer(
            d_model=cfg.encoding_size,
            nhead=cfg.mha_num_attention_heads,
            dim_feedforward=cfg.mha_ff_dim_factor * cfg.encoding_size,
            dropout=cfg.transformer_dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.sa_encoder = nn.TransformerEncoder(
            self.sa_layer, num_layers=cfg.mha_num_attention_layers, enable_nested_tensor=False
        )
        # Plain attributes (not buffers: absent from the official state dict). Row 0: goal used; 1: masked.
        goal_mask = torch.zeros(1, n_tok, dtype=torch.bool)
        goal_mask[:, -1] = True
        no_mask = torch.zeros(1, n_tok, dtype=torch.bool)
        self.all_masks = torch.cat([no_mask, goal_mask], dim=0)
        self.avg_pool_mask = torch.cat(
            [1 - no_mask.float(), (1 - goal_mask.float()) * (n_tok / (n_tok - 1))], dim=0
        )

    def encode_obs(self, obs_img: torch.Tensor) -> torch.Tensor:
        """Encode the context frames with the shared obs encoder.

        Args:
            obs_img: (B, 3 * (context_size + 1), H, W) normalised frames, oldest first.

        Returns:
            (B, context_size + 1, D) tokens.
        """
        b = obs_img.shape[0]
        n = self.context_size + 1
        per = obs_img.shape[1] // n  # 3 (images) or C (cached trunk features)
        frames = torch.cat(torch.split(obs_img, per, dim=1), dim=0)  # (n * B, per, H, W), frame-major
        enc = self.encode_frames(frames)
        return enc.reshape(n, b, self.obs_encoding_size).transpose(0, 1)

    def features(self, frames: torch.Tensor) -> torch.Tensor:
        """Frozen-trunk features of frames; features (C channels) pass through unchanged.

        Args:
            frames: (N, 3, H, W) normalised frames or (N, C, h, w) features.

        Returns:
            (N, C, h, w) features; the frames themselves for the published (trainable) encoder.
        """
        if self.trunk is None or frames.shape[1] != 3:
            return frames
        return self.trunk(frames)

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """Obs-encoder token of individual frames (per-frame, so tokens of past frames can be cached).

        Args:
            frames: (N, 3, H, W) normalised frames (frozen encoder: or (N, C, h, w) trunk features).

        Returns:
            (N, D) tokens, equal to the matching rows of :meth:`encode_obs`.
        """
        if self.frozen:
            tok: torch.Tensor = self.obs_encoder(self.features(frames))
            return tok
        out: torch.Tensor = self.compress_obs_enc(self.obs_encoder.pooled_features(frames))
        return out

    def encode_goal(self, obs_img: torch.Tensor, goal_img: torch.Tensor) -> torch.Tensor:
        """Encode the current frame stacked with the goal image.

        Args:
            obs_img: (B, 3 * (context_size + 1), H, W) (only the last 3 channels are used) or (B, 3, H, W).
            goal_img: (B, 3, H, W) normalised goal images.

        Returns:
            (B, 1, D) goal token.
        """
        if self.frozen:
            per = goal_img.shape[1]
            f_obs, f_goal = self.features(obs_img[:, -per:]), self.features(goal_img)
            tok: torch.Tensor = self.goal_encoder(f_obs, f_goal)
            if self.goal_corr_encoder is not None:
                tok = tok + self.goal_corr_encoder(f_obs, f_goal)
            return tok.unsqueeze(1)
        obsgoal = torch.cat([obs_img[:, -3:], goal_img], dim=1)
        return self.compress_goal_enc(self.goal_encoder.pooled_features(obsgoal)).unsqueeze(1)

    def fuse(
        self, obs_tokens: torch.Tensor, goal_tokens: torch.Tensor, input_goal_mask: torch.Tensor
    ) -> torch.Tensor:
        """Transformer over obs + goal tokens with goal masking, then the masked average pool.

        Args:
            obs_tokens: (B, context_size + 1, D).
            goal_tokens: (B, 1, D).
            input_goal_mask: (B,) long/bool, 1 = goal masked (ignored), 0 = goal used.

        Returns:
            (B, D) context vector.
        """
        x = torch.cat([obs_tokens, goal_tokens], dim=1)
        m = input_goal_mask.long().to(x.device)
        pad = torch.index_select(self.all_masks.to(x.device), 0, m)
        x = self.positional_encoding(x)
        tokens = self.sa_encoder(x, src_key_padding_mask=pad)
        avg = torch.index_select(self.avg_pool_mask.to(x.device), 0, m).unsqueeze(-1)
        return torch.mean(tokens * avg, dim=1)

    def forward(
        self, obs_img: torch.Tensor, goal_img: torch.Tensor, input_goal_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Full vision encoder, as ``NoMaD_ViNT.forward``.

        Args:
            obs_img: (B, 3 * (context_size + 1), H, W).
            goal_img: (B, 3, H, W).
            input_goal_mask: (B,) 1 = masked goal; required (the official code fails without it).

        Returns:
            (B, D) observation/goal context.

        Raises:
            InputShapeError: wrong channel counts or a missing mask.
        """
        per = 3
        if self.frozen and obs_img.ndim == 4 and obs_img.shape[1] == self.feature_shape[0] * (self.context_size + 1):
            per = self.feature_shape[0]  # cached trunk features (training)
        n_ch = per * (self.context_size + 1)
        if obs_img.ndim != 4 or obs_img.shape[1] != n_ch:
            raise InputShapeError(f"obs_img: expected (B, {n_ch}, H, W), got {tuple(obs_img.shape)}")
        if goal_img.ndim != 4 or goal_img.shape[1] != per or goal_img.shape[0] != obs_img.shape[0]:
            raise InputShapeError(
                f"goal_img: expected ({obs_img.shape[0]}, {per}, H, W), got {tuple(goal_img.shape)}"
            )
        if input_goal_mask is None or input_goal_mask.shape != (obs_img.shape[0],):
            raise InputShapeError("input_goal_mask: expected a (B,) tensor (1 = goal masked)")
        return self.fuse(self.encode_obs(obs_img), self.encode_goal(obs_img, goal_img), input_goal_mask)


class DenseNetwork(nn.Module):
    """Temporal-distance head: Linear D -> D/4 -> D/16 -> 1 with ReLUs (keys ``network.{0,2,4}``)."""

    def __init__(self, embedding_dim: int) -> None:
        """Args:
        embedding_dim: context size D.
        """
        super().__init__()
        self.embedding_dim = embedding_dim
        self.network = nn.Sequential(
            nn.Linear(embedding_dim, embedding_dim // 4),
            nn.ReLU(),
            nn.Linear(embedding_dim // 4, embedding_dim // 16),
            nn.ReLU(),
            nn.Linear(embedding_dim // 16, 1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, D) -> (B, 1) predicted temporal distance (frames)."""
        out: torch.Tensor = self.network(x.reshape(-1, self.embedding_dim))
        return out


class NoMaD(nn.Module):
    """The official wrapper: ``forward(func_name, **kw)`` with func_name in
    vision_encoder/noise_pred_net/dist_pred_net."""

    def __init__(
        self, vision_encoder: NoMaDViNT, noise_pred_net: ConditionalUnet1D, dist_pred_net: DenseNetwork
    ) -> None:
        """Args:
        vision_encoder: the NoMaDViNT.
        noise_pred_net: the ConditionalUnet1D.
        dist_pred_net: the DenseNetwork.
        """
        super().__init__()
        self.vision_encoder = vision_encoder
        self.noise_pred_net = noise_pred_net
        self.dist_pred_net = dist_pred_net
        self.config: NomadConfig = NomadConfig()

    def forward(self, func_name: str, **kwargs: Any) -> torch.Tensor:
        """Dispatch like the official ``NoMaD.forward``.

        Args:
            func_name: "vision_encoder" (obs_img, goal_img, input_goal_mask) | "noise_pred_net" (sample,
                timestep, global_cond) | "dist_pred_net" (obsgoal_cond).
            **kwargs: the named inputs of that part.

        Returns:
            (B, D) context, (B, T, 2) noise or (B, 1) distances.

        Raises:
            VnmConfigError: unknown ``func_name``.
        """
        if func_name == "vision_encoder":
            return self.vision_encoder(
                kwargs["obs_img"], kwargs["goal_img"], input_goal_mask=kwargs["input_goal_mask"]
            )
        if func_name == "noise_pred_net":
            return self.noise_pred_net(
                sample=kwargs["sample"], timestep=kwargs["timestep"], global_cond=kwargs["global_cond"]
            )
        if func_name == "dist_pred_net":
            return self.dist_pred_net(kwargs["obsgoal_cond"])
        raise VnmConfigError(f"func_name: unknown {func_name!r}")


def build_model(cfg: NomadConfig | None = None) -> NoMaD:
    """Build a randomly initialised NoMaD (the caller seeds torch, e.g. via ``torch.manual_seed`` in a
    fork_rng).

    Args:
        cfg: configuration (default: published ``nomad.yaml``).

    Returns:
        The model with ``model.config`` set.
    """
    cfg = cfg or NomadConfig()
    model = NoMaD(
        NoMaDViNT(cfg),
        ConditionalUnet1D(
            input_dim=2,
            global_cond_dim=cfg.encoding_size,
            diffusion_step_embed_dim=cfg.diffusion_step_embed_dim,
            down_dims=cfg.down_dims,
            kernel_size=cfg.unet_kernel_size,
            n_groups=cfg.unet_n_groups,
        ),
        DenseNetwork(cfg.encoding_size),
    )
    model.config = cfg
    return model


def build_model_seeded(cfg: NomadConfig | None, seed: int) -> NoMaD:
    """Build a model whose initial weights depend only on ``seed`` (global RNG state is restored afterwards).

    Args:
        cfg: configuration.
        seed: initialisation seed.

    Returns:
        The model.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build_model(cfg)


def count_parameters(model: nn.Module) -> int:
    """Number of parameters (buffers excluded)."""
    return sum(p.numel() for p in model.parameters())


def save_checkpoint(model: NoMaD, path: str | Path, with_config: bool = True) -> None:
    """Save a state dict in the official layout.

    Args:
        model: the model.
        path: output ``.pth`` file.
        with_config: if True write ``{"model": state_dict, "config": NomadConfig dict}`` (needed to rebuild a
            non-default config); if False write the bare state dict exactly like the official ``nomad.pth``.
    """
    sd = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    obj: Any = {"model": sd, "config": model.config.to_dict()} if with_config else sd
    torch.save(obj, str(path))


def _strip_prefix(sd: dict[str, Any], prefix: str) -> dict[str, Any]:
    if sd and all(k.startswith(prefix) for k in sd):
        return {k[len(prefix) :]: v for k, v in sd.items()}
    return sd


def _as_state_dict(obj: Any, path: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any] | None]:
    cfg_dict: dict[str, Any] | None = None
    if isinstance(obj, dict) and "model" in obj:
        cfg_dict = obj.get("config") if isinstance(obj.get("config"), dict) else None
        obj = obj["model"]
    if isinstance(obj, nn.Module):
        inner = getattr(obj, "module", None)
        obj = inner.state_dict() if isinstance(inner, nn.Module) else obj.state_dict()
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise CheckpointError(
            f"{path}: not a NoMaD state dict (expected a dict of tensors, a {{'model': ...}} dict "
            "or a pickled module)"
        )
    return _strip_prefix(dict(obj), "module."), cfg_dict


def check_state_dict(model: nn.Module, sd: dict[str, torch.Tensor], source: str) -> None:
    """Strict key and shape check of ``sd`` against ``model``.

    Args:
        model: the target model.
        sd: state dict to load.
        source: file name for the error message.

    Raises:
        CheckpointError: listing missing keys, unexpected keys and shape mismatches.
    """
    own = model.state_dict()
    missing = sorted(set(own) - set(sd))
    unexpected = sorted(set(sd) - set(own))
    shapes = sorted(
        f"{k}: checkpoint {tuple(sd[k].shape)} vs model {tuple(own[k].shape)}"
        for k in set(own) & set(sd)
        if tuple(sd[k].shape) != tuple(own[k].shape)
    )
    if missing or unexpected or shapes:

        def head(items: list[str]) -> str:
            return ", ".join(items[:20]) + (f", ... (+{len(items) - 20})" if len(items) > 20 else "")

        raise CheckpointError(
            f"{source}: state dict does not match the NoMaD layout: "
            f"{len(missing)} missing [{head(missing)}]; {len(unexpected)} unexpected [{head(unexpected)}]; "
            f"{len(shapes)} shape mismatches [{head(shapes)}]"
        )


def load_checkpoint(path: str | Path, cfg: NomadConfig | None = None, allow_pickle: bool = False) -> NoMaD:
    """Load an official or own NoMaD checkpoint with strict key checks.

    Accepted layouts: a bare state dict (official ``nomad.pth``), ours
    ``{"model": state_dict[, "config": {...}]}``, and ``{"model": pickled module}`` (GNM/ViNT style,
    optionally DataParallel ``module.`` prefixed; needs ``allow_pickle=True`` because it runs pickle code).

    Args:
        path: ``.pth`` file.
        cfg: model configuration; default: the one stored in the file, else the published ``nomad.yaml``.
        allow_pickle: permit full (unsafe) unpickling when the file holds more than tensors.

    Returns:
        The model in eval mode.

    Raises:
        CheckpointError: unreadable file, unknown layout, or missing/unexpected keys or shape mismatches.
    """
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: checkpoint file not found")
    try:
        obj = torch.load(str(p), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many types for bad files
        if not allow_pickle:
            raise CheckpointError(
                f"{p}: cannot load with weights_only=True ({type(exc).__name__}: {exc}); "
                "pass allow_pickle=True for a pickled-module checkpoint you trust"
            ) from exc
        try:
            obj = torch.load(str(p), map_location="cpu", weights_only=False)
        except Exception as exc2:  # noqa: BLE001
            raise CheckpointError(f"{p}: unreadable checkpoint ({type(exc2).__name__}: {exc2})") from exc2
    sd, cfg_dict = _as_state_dict(obj, p)
    if cfg is None:
        cfg = NomadConfig.from_dict(cfg_dict) if cfg_dict is not None else NomadConfig()
        pe = sd.get("vision_encoder.positional_encoding.pos_enc")
        if cfg_dict is None and pe is not None and pe.ndim == 3 and pe.shape[1] != cfg.context_size + 2:
            cfg = replace(cfg, context_size=int(pe.shape[1]) - 2)
    model = build_model_seeded(cfg, 0)
    check_state_dict(model, sd, str(p))
    model.load_state_dict(sd, strict=True)
    model.eval()
    return model
