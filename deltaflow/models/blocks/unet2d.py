"""The 2D U-Net of FastFlow3D (Jund et al., RA-L 2021), used with shared weights by FastFlow3D and DeFlow.

Each frame's 32-channel pseudo-image goes through the same 3-step encoder (stride-2 3×3 convs at
64, 128, 256 channels); the decoder fuses the two frames' features step by step, upsampling
bilinearly (no transposed convs) onto the concatenated skip connections, and ends at 64 channels
at full resolution. Module names match the reference checkpoints (``backbone.encoder_step_1.0.conv``…).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# Three stride-2 steps: H and W must be divisible by 8 so that ×2 upsampling lands on the skips.
UNET2D_DOWNSAMPLE = 8


class ConvWithNorms(nn.Module):
    """Conv2d (with bias) → BatchNorm2d → GELU."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int, padding: int):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride, padding)
        self.batchnorm = nn.BatchNorm2d(out_channels)
        self.nonlinearity = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv(x)
        # As the reference: a 1×1 map skips BatchNorm (one value per channel cannot be normalised).
        if x.shape[2] != 1 or x.shape[3] != 1:
            x = self.batchnorm(x)
        return self.nonlinearity(x)


class BilinearUpsample(nn.Module):
    def __init__(self, scale_factor: int):
        super().__init__()
        self.scale_factor = scale_factor

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.interpolate(x, scale_factor=self.scale_factor, mode="bilinear", align_corners=False)


class UpsampleSkip(nn.Module):
    """1×1 conv + ×2 bilinear upsampling of the coarse input, 1×1 conv of the skip, concatenate,
    two 3×3 convs (no norm, no activation: the reference's layout)."""

    def __init__(self, skip_channels: int, latent_channels: int, out_channels: int):
        super().__init__()
        self.u1_u2 = nn.Sequential(nn.Conv2d(skip_channels, latent_channels, 1, 1, 0), BilinearUpsample(2))
        self.u3 = nn.Conv2d(latent_channels, latent_channels, 1, 1, 0)
        self.u4_u5 = nn.Sequential(nn.Conv2d(2 * latent_channels, out_channels, 3, 1, 1),
                                   nn.Conv2d(out_channels, out_channels, 3, 1, 1))

    def forward(self, coarse: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return self.u4_u5(torch.cat([self.u1_u2(coarse), self.u3(skip)], dim=1))


def _encoder_step(c_in: int, c_out: int, num_convs: int) -> nn.Sequential:
    return nn.Sequential(ConvWithNorms(c_in, c_out, 3, 2, 1),
                         *(ConvWithNorms(c_out, c_out, 3, 1, 1) for _ in range(num_convs - 1)))


class FastFlow3DUNet(nn.Module):
    """(P_t−1 image, P_t image), each (B, 32, H, W) → (B, 64, H, W)."""

    in_channels = 32
    out_channels = 64

    def __init__(self):
        super().__init__()
        self.encoder_step_1 = _encoder_step(32, 64, 4)
        self.encoder_step_2 = _encoder_step(64, 128, 6)
        self.encoder_step_3 = _encoder_step(128, 256, 6)
        self.decoder_step1 = UpsampleSkip(512, 256, 256)
        self.decoder_step2 = UpsampleSkip(256, 128, 128)
        self.decoder_step3 = UpsampleSkip(128, 64, 64)
        self.decoder_step4 = nn.Conv2d(64, 64, 3, 1, 1)

    def encode(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        f = self.encoder_step_1(image)
        l = self.encoder_step_2(f)
        return f, l, self.encoder_step_3(l)

    def forward(self, image0: torch.Tensor, image1: torch.Tensor) -> torch.Tensor:
        for name, img in (("P_t-1", image0), ("P_t", image1)):
            if img.dim() != 4 or img.shape[1] != self.in_channels:
                raise ValueError(f"{name} pseudo-image must be (B, {self.in_channels}, H, W), got {tuple(img.shape)}")
        f0, l0, r0 = self.encode(image0)
        f1, l1, r1 = self.encode(image1)   # same weights for both frames
        # Frame order in every concatenation: P_t−1 first, then P_t (the reference's order).
        s = self.decoder_step1(torch.cat([r0, r1], 1), torch.cat([l0, l1], 1))
        t = self.decoder_step2(s, torch.cat([f0, f1], 1))
        u = self.decoder_step3(t, torch.cat([image0, image1], 1))
        return self.decoder_step4(u)
