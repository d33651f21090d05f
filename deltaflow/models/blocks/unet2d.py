"""The 2D U-Net of FastFlow3D (Jund et al., RA-L 2021), used with shared weights by FastFlow3D, DeFlow and
DeFlow++.

Each frame's 32-channel pseudo-image goes through the same 3-step encoder (stride-2 3×3 convs at
64, 128, 256 channels); the decoder fuses the frames' features step by step, upsampling
bilinearly (no transposed convs) onto the concatenated skip connections, and ends at 32 channels per
frame at full resolution (64 for two frames; the reference's ``UNetThreeFrame`` is this with three:
decoder widths 768/384/192/96). Module names match the reference checkpoints
(``backbone.encoder_step_1.0.conv``…).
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
    """``num_frames`` pseudo-images, each (B, 32, H, W), oldest first → (B, 32·num_frames, H, W)."""

    in_channels = 32

    def __init__(self, num_frames: int = 2):
        super().__init__()
        if num_frames < 2:
            raise ValueError(f"the U-Net fuses at least 2 frames, got {num_frames}")
        n = self.num_frames = num_frames
        self.out_channels = 32 * n
        self.encoder_step_1 = _encoder_step(32, 64, 4)
        self.encoder_step_2 = _encoder_step(64, 128, 6)
        self.encoder_step_3 = _encoder_step(128, 256, 6)
        self.decoder_step1 = UpsampleSkip(256 * n, 128 * n, 128 * n)
        self.decoder_step2 = UpsampleSkip(128 * n, 64 * n, 64 * n)
        self.decoder_step3 = UpsampleSkip(64 * n, 32 * n, 32 * n)
        self.decoder_step4 = nn.Conv2d(32 * n, 32 * n, 3, 1, 1)

    def encode(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        f = self.encoder_step_1(image)
        l = self.encoder_step_2(f)
        return f, l, self.encoder_step_3(l)

    def forward(self, *images: torch.Tensor) -> torch.Tensor:
        if len(images) != self.num_frames:
            raise ValueError(f"this U-Net fuses {self.num_frames} pseudo-images, got {len(images)}")
        for i, img in enumerate(images):
            if img.dim() != 4 or img.shape[1] != self.in_channels:
                raise ValueError(f"pseudo-image {i} (oldest first) must be (B, {self.in_channels}, H, W), "
                                 f"got {tuple(img.shape)}")
        levels = [self.encode(img) for img in images]   # same weights for every frame
        # Frame order in every concatenation: oldest first, P_t last (the reference's order).
        f, l, r = (torch.cat([lv[k] for lv in levels], 1) for k in range(3))
        s = self.decoder_step1(r, l)
        t = self.decoder_step2(s, f)
        u = self.decoder_step3(t, torch.cat(images, 1))
        return self.decoder_step4(u)
