"""ConditionalUnet1D noise-prediction network (diffusion_policy layout, as used by NoMaD).

Parameter names match ``diffusion_policy/model/diffusion/conditional_unet1d.py`` so that the official
``noise_pred_net.*`` keys load strictly: ``diffusion_step_encoder.{1,3}``, ``down_modules.i.{0,1,2}``,
``mid_modules.{0,1}``, ``up_modules.i.{0,1,2}``, ``final_conv.{0,1}``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import cast

import torch
from torch import nn

from pipeline.vnm.errors import InputShapeError


class SinusoidalPosEmb(nn.Module):
    """Sinusoidal embedding of the diffusion step (no parameters)."""

    def __init__(self, dim: int) -> None:
        """Args:
        dim: embedding size (even).
        """
        super().__init__()
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Embed steps.

        Args:
            x: (B,) timesteps.

        Returns:
            (B, dim) embedding: [sin, cos].
        """
        half = self.dim // 2
        scale = math.log(10000) / (half - 1)
        freqs = torch.exp(torch.arange(half, device=x.device, dtype=torch.float32) * -scale)
        emb = x.float()[:, None] * freqs[None, :]
        return torch.cat((emb.sin(), emb.cos()), dim=-1)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish (keys ``block.0``, ``block.1``)."""

    def __init__(self, inp_channels: int, out_channels: int, kernel_size: int, n_groups: int = 8) -> None:
        """Args:
        inp_channels: input channels.
        out_channels: output channels.
        kernel_size: odd kernel size (same padding).
        n_groups: GroupNorm groups.
        """
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(inp_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_channels),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C_in, T) -> (B, C_out, T)."""
        out: torch.Tensor = self.block(x)
        return out


class Downsample1d(nn.Module):
    """Strided conv halving the horizon (key ``conv``)."""

    def __init__(self, dim: int) -> None:
        """Args:
        dim: channels.
        """
        super().__init__()
        self.conv = nn.Conv1d(dim, dim, 3, 2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, T) -> (B, C, T / 2)."""
        out: torch.Tensor = self.conv(x)
        return out


class Upsample1d(nn.Module):
    """Transposed conv doubling the horizon (key ``conv``)."""

    def __init__(self, dim: int) -> None:
        """Args:
        dim: channels.
        """
        super().__init__()
        self.conv = nn.ConvTranspose1d(dim, dim, 4, 2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, T) -> (B, C, 2 T)."""
        out: torch.Tensor = self.conv(x)
        return out


class ConditionalResidualBlock1D(nn.Module):
    """Two Conv1dBlocks with FiLM-bias conditioning and a residual 1x1 conv."""

    def __init__(
        self, in_channels: int, out_channels: int, cond_dim: int, kernel_size: int = 3, n_groups: int = 8
    ) -> None:
        """Args:
        in_channels: input channels.
        out_channels: output channels.
        cond_dim: conditioning vector size (step embedding + global condition).
        kernel_size: conv kernel.
        n_groups: GroupNorm groups.
        """
        super().__init__()
        self.blocks = nn.ModuleList(
            [
                Conv1dBlock(in_channels, out_channels, kernel_size, n_groups=n_groups),
                Conv1dBlock(out_channels, out_channels, kernel_size, n_groups=n_groups),
            ]
        )
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, out_channels))
        self.residual_conv: nn.Module = (
            nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()
        )

    def forward(
        self, x: torch.Tensor, cond: torch.Tensor | None, film: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Apply the block.

        Args:
            x: (B, C_in, T).
            cond: (B, cond_dim) conditioning, or None when ``film`` is given.
            film: optional precomputed ``cond_encoder(cond)``, (B or 1, C_out).

        Returns:
            (B, C_out, T).
        """
        if film is None:
            film = self.cond_encoder(cond)
        out = self.blocks[0](x) + film.unsqueeze(-1)
        out = self.blocks[1](out)
        res: torch.Tensor = self.residual_conv(x)
        return out + res


class ConditionalUnet1D(nn.Module):
    """1D U-Net predicting the diffusion noise of an action sequence, conditioned on step and observation."""

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        diffusion_step_embed_dim: int = 256,
        down_dims: Sequence[int] = (64, 128, 256),
        kernel_size: int = 3,
        n_groups: int = 8,
    ) -> None:
        """Build the network.

        Args:
            input_dim: action dimension (2 for planar waypoint deltas).
            global_cond_dim: observation/goal context size (NoMaD: 256).
            diffusion_step_embed_dim: step embedding size.
            down_dims: channels of the down path (NoMaD: 64, 128, 256).
            kernel_size: conv kernel size.
            n_groups: GroupNorm groups.
        """
        super().__init__()
        all_dims = [input_dim, *down_dims]
        start_dim = down_dims[0]
        dsed = diffusion_step_embed_dim
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, dsed * 4), nn.Mish(), nn.Linear(dsed * 4, dsed)
        )
        cond_dim = dsed + global_cond_dim
        in_out = list(zip(all_dims[:-1], all_dims[1:], strict=True))
        mid = all_dims[-1]
        self.mid_modules = nn.ModuleList(
            [
                ConditionalResidualBlock1D(mid, mid, cond_dim, kernel_size, n_groups),
                ConditionalResidualBlock1D(mid, mid, cond_dim, kernel_size, n_groups),
            ]
        )
        self.down_modules = nn.ModuleList()
        for ind, (d_in, d_out) in enumerate(in_out):
            is_last = ind >= len(in_out) - 1
            self.down_modules.append(
                nn.ModuleList(
                    [
                        ConditionalResidualBlock1D(d_in, d_out, cond_dim, kernel_size, n_groups),
                        ConditionalResidualBlock1D(d_out, d_out, cond_dim, kernel_size, n_groups),
                        Downsample1d(d_out) if not is_last else nn.Identity(),
                    ]
                )
            )
        self.up_modules = nn.ModuleList()
        for ind, (d_in, d_out) in enumerate(reversed(in_out[1:])):
            is_last = ind >= len(in_out) - 1
            self.up_modules.append(
                nn.ModuleList(
                    [
                        ConditionalResidualBlock1D(d_out * 2, d_in, cond_dim, kernel_size, n_groups),
                        ConditionalResidualBlock1D(d_in, d_in, cond_dim, kernel_size, n_groups),
                        Upsample1d(d_in) if not is_last else nn.Identity(),
                    ]
                )
            )
        self.final_conv = nn.Sequential(
            Conv1dBlock(start_dim, start_dim, kernel_size=kernel_size), nn.Conv1d(start_dim, input_dim, 1)
        )
        self.horizon_multiple = 2 ** (len(down_dims) - 1)

    def residual_blocks(self) -> list[ConditionalResidualBlock1D]:
        """The conditional blocks in execution order (down, mid, up)."""
        out: list[ConditionalResidualBlock1D] = []
        for stage in self.down_modules:
            out.extend(cast(nn.ModuleList, stage)[:2])  # type: ignore[arg-type]
        out.extend(self.mid_modules)  # type: ignore[arg-type]
        for stage in self.up_modules:
            out.extend(cast(nn.ModuleList, stage)[:2])  # type: ignore[arg-type]
        return out

    def precompute_film(self, timesteps: torch.Tensor, global_cond: torch.Tensor) -> list[torch.Tensor]:
        """FiLM biases of every residual block for a set of (timestep, condition) rows.

        Lets a sampler evaluate the conditioning once per trajectory instead of once per step and sample
        (the condition is shared by all samples of one goal); values are identical to :meth:`forward`'s.

        Args:
            timesteps: (S,) diffusion steps.
            global_cond: (S, global_cond_dim) or (global_cond_dim,) condition.

        Returns:
            One (S, C_block) tensor per block of :meth:`residual_blocks`.
        """
        gc = global_cond if global_cond.ndim == 2 else global_cond[None].expand(timesteps.shape[0], -1)
        feat = torch.cat([self.diffusion_step_encoder(timesteps), gc], dim=-1)
        return [b.cond_encoder(feat) for b in self.residual_blocks()]

    def forward_film(self, sample: torch.Tensor, films: list[torch.Tensor]) -> torch.Tensor:
        """:meth:`forward` with precomputed FiLM biases (one (B or 1, C) tensor per residual block).

        Args:
            sample: (B, T, input_dim) noisy normalised action deltas.
            films: from :meth:`precompute_film`, rows selected for the current step.

        Returns:
            (B, T, input_dim) predicted noise.
        """
        x = sample.transpose(1, 2)
        it = iter(films)
        skips = []
        for stage in self.down_modules:
            resnet, resnet2, down = cast(nn.ModuleList, stage)
            x = resnet2(resnet(x, None, next(it)), None, next(it))
            skips.append(x)
            x = down(x)
        for mid in self.mid_modules:
            x = mid(x, None, next(it))
        for stage in self.up_modules:
            resnet, resnet2, up = cast(nn.ModuleList, stage)
            x = torch.cat((x, skips.pop()), dim=1)
            x = up(resnet2(resnet(x, None, next(it)), None, next(it)))
        x = self.final_conv(x)
        return x.transpose(1, 2)

    def forward(
        self, sample: torch.Tensor, timestep: torch.Tensor | int, global_cond: torch.Tensor
    ) -> torch.Tensor:
        """Predict the noise in ``sample``.

        Args:
            sample: (B, T, input_dim) noisy normalised action deltas; T divisible by 2^(len(down_dims)-1).
            timestep: int, 0-d tensor or (B,) tensor of diffusion steps.
            global_cond: (B, global_cond_dim) observation/goal context.

        Returns:
            (B, T, input_dim) predicted noise.

        Raises:
            InputShapeError: ``sample`` is not 3-D or its horizon is not divisible.
        """
        if sample.ndim != 3 or sample.shape[1] % self.horizon_multiple:
            raise InputShapeError(
                f"sample: expected (B, T, D) with T divisible by {self.horizon_multiple}, "
                f"got {tuple(sample.shape)}"
            )
        x = sample.transpose(1, 2)
        ts = torch.as_tensor(timestep, device=sample.device)
        if ts.ndim == 0:
            ts = ts[None]
        ts = ts.expand(sample.shape[0])
        feat = torch.cat([self.diffusion_step_encoder(ts), global_cond], dim=-1)
        skips = []
        for stage in self.down_modules:
            resnet, resnet2, down = cast(nn.ModuleList, stage)
            x = resnet2(resnet(x, feat), feat)
            skips.append(x)
            x = down(x)
        for mid in self.mid_modules:
            x = mid(x, feat)
        for stage in self.up_modules:
            resnet, resnet2, up = cast(nn.ModuleList, stage)
            x = torch.cat((x, skips.pop()), dim=1)
            x = up(resnet2(resnet(x, feat), feat))
        x = self.final_conv(x)
        return x.transpose(1, 2)
