"""The Monodepth2 architecture, written from its published description.

* Encoder: ResNet18 (BasicBlocks [2, 2, 2, 2]), input normalised inside as (x - 0.45) / 0.225,
  returning the five feature maps at strides 2, 4, 8, 16, 32 (64, 64, 128, 256, 512 channels).
  Parameter names follow torchvision's ResNet under an ``encoder.`` prefix, so a Monodepth2 /
  Endo-Depth ``encoder.pth`` loads directly.
* Depth decoder: for i = 4..0, a 3x3 conv block (reflection padding, ELU), nearest 2x
  upsampling, concatenation with the encoder skip i-1, a second conv block; sigmoid disparity
  heads at scales 0..3. Parameters live in an ``nn.ModuleList`` named ``decoder`` in the order
  (4,0), (4,1), ..., (0,1), then dispconv 0..3, matching ``depth.pth``.
* Pose decoder (for the monocular loss): squeeze 1x1, two 3x3 convs, a 1x1 to 6 DoF per
  frame pair, scaled by 0.01 (axis-angle and translation).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

ENCODER_CHANNELS = [64, 64, 128, 256, 512]
DECODER_CHANNELS = [16, 32, 64, 128, 256]


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18(nn.Module):
    """ResNet18 with torchvision's parameter names (``fc`` kept for checkpoint compatibility)."""

    def __init__(self, in_channels: int = 3, width: float = 1.0):
        super().__init__()
        ch = [max(8, int(c * width)) for c in (64, 128, 256, 512)]
        self.conv1 = nn.Conv2d(in_channels, ch[0], 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(ch[0])
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(ch[0], ch[0]), BasicBlock(ch[0], ch[0]))
        self.layer2 = nn.Sequential(BasicBlock(ch[0], ch[1], 2), BasicBlock(ch[1], ch[1]))
        self.layer3 = nn.Sequential(BasicBlock(ch[1], ch[2], 2), BasicBlock(ch[2], ch[2]))
        self.layer4 = nn.Sequential(BasicBlock(ch[2], ch[3], 2), BasicBlock(ch[3], ch[3]))
        self.fc = nn.Linear(ch[3], 1000)
        self.channels = [ch[0], ch[0], ch[1], ch[2], ch[3]]
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)


class ResnetEncoder(nn.Module):
    """Image(s) in [0, 1] -> five feature maps. ``num_input_images`` = 2 for the pose network."""

    def __init__(self, num_input_images: int = 1, width: float = 1.0):
        super().__init__()
        self.encoder = ResNet18(3 * num_input_images, width)
        self.num_ch_enc = self.encoder.channels

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = (x - 0.45) / 0.225
        e = self.encoder
        f0 = e.relu(e.bn1(e.conv1(x)))
        f1 = e.layer1(e.maxpool(f0))
        f2 = e.layer2(f1)
        f3 = e.layer3(f2)
        f4 = e.layer4(f3)
        return [f0, f1, f2, f3, f4]


class Conv3x3(nn.Module):
    """Reflection padding then a 3x3 convolution."""

    def __init__(self, in_ch: int, out_ch: int):
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(in_ch, out_ch, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(self.pad(x))


class ConvBlock(nn.Module):
    """Conv3x3 then ELU."""

    def __init__(self, in_ch: int, out_ch: int):
        super().__init__()
        self.conv = Conv3x3(in_ch, out_ch)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.nonlin(self.conv(x))


class DepthDecoder(nn.Module):
    """Encoder features -> sigmoid disparities at scales 0..3 (scale s is 1 / 2^s of the input)."""

    def __init__(self, num_ch_enc: list[int], scales=range(4)):
        super().__init__()
        self.scales = list(scales)
        enc = num_ch_enc
        dec = DECODER_CHANNELS
        blocks: list[nn.Module] = []
        for i in range(4, -1, -1):
            in_ch = enc[-1] if i == 4 else dec[i + 1]
            blocks.append(ConvBlock(in_ch, dec[i]))
            in_ch = dec[i] + (enc[i - 1] if i > 0 else 0)
            blocks.append(ConvBlock(in_ch, dec[i]))
        for s in range(4):
            blocks.append(Conv3x3(dec[s], 1))
        self.decoder = nn.ModuleList(blocks)

    def forward(self, features: list[torch.Tensor]) -> dict[int, torch.Tensor]:
        out: dict[int, torch.Tensor] = {}
        x = features[-1]
        for k, i in enumerate(range(4, -1, -1)):
            x = self.decoder[2 * k](x)
            x = F.interpolate(x, scale_factor=2, mode="nearest")
            if i > 0:
                x = torch.cat([x, features[i - 1]], 1)
            x = self.decoder[2 * k + 1](x)
            if i in self.scales:
                out[i] = torch.sigmoid(self.decoder[10 + i](x))
        return out


class PoseDecoder(nn.Module):
    """Encoder features of a frame pair -> axis-angle (3) and translation (3), scaled by 0.01."""

    def __init__(self, num_ch_enc: list[int]):
        super().__init__()
        self.squeeze = nn.Conv2d(num_ch_enc[-1], 256, 1)
        self.pose0 = nn.Conv2d(256, 256, 3, 1, 1)
        self.pose1 = nn.Conv2d(256, 256, 3, 1, 1)
        self.pose2 = nn.Conv2d(256, 6, 1)

    def forward(self, features: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        x = F.relu(self.squeeze(features[-1]))
        x = F.relu(self.pose0(x))
        x = F.relu(self.pose1(x))
        x = self.pose2(x).mean(3).mean(2)
        x = 0.01 * x.view(-1, 6)
        return x[:, :3], x[:, 3:]


class DepthNet(nn.Module):
    """Encoder + decoder returning only the full-resolution disparity (what is exported)."""

    def __init__(self, encoder: ResnetEncoder, decoder: DepthDecoder):
        super().__init__()
        self.encoder = encoder
        self.decoder = decoder

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encoder(image))[0]


def disp_to_depth(disp: torch.Tensor, min_depth: float = 0.1, max_depth: float = 100.0):
    """Monodepth2's conversion: returns (scaled disparity, depth) in network units."""
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    scaled = min_disp + (max_disp - min_disp) * disp
    return scaled, 1.0 / scaled
