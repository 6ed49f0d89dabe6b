"""ResNet-18/34/50 with torchvision's module and parameter names (no torchvision needed).

The names (``conv1``, ``bn1``, ``layer1.0.conv1``, ``layer2.0.downsample.0``, ``fc``, ...)
match ``torchvision.models.resnet`` exactly, so the Monodepth2 encoder files, which wrap a
torchvision ResNet as ``encoder.``, load parameter for parameter. ``fc`` is kept (unused in
the Monodepth2 forward) because the released files contain it and Monodepth2's own loader
loads the encoder strictly.
"""

from __future__ import annotations

import torch
from torch import nn

# blocks per stage for each depth, and whether it uses bottleneck blocks
RESNET_LAYOUTS = {18: ((2, 2, 2, 2), False), 34: ((3, 4, 6, 3), False), 50: ((3, 4, 6, 3), True)}


def conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, kernel_size=3, stride=stride, padding=1, bias=False)


def conv1x1(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, kernel_size=1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    """conv3x3-BN-ReLU-conv3x3-BN plus identity (or a 1x1 conv + BN downsample)."""

    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = conv3x3(cin, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """1x1-3x3-1x1 bottleneck (torchvision v1.5: stride on the 3x3)."""

    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = conv1x1(cin, planes)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = conv3x3(planes, planes, stride)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = conv1x1(planes, planes * self.expansion)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """A torchvision-layout ResNet; ``forward`` is the classifier, ``stages`` the feature taps."""

    def __init__(self, num_layers: int = 18, num_classes: int = 1000):
        super().__init__()
        if num_layers not in RESNET_LAYOUTS:
            raise ValueError(f"num_layers must be one of {sorted(RESNET_LAYOUTS)}, got {num_layers}")
        blocks, bottleneck = RESNET_LAYOUTS[num_layers]
        block = Bottleneck if bottleneck else BasicBlock
        self.num_layers = num_layers
        self.inplanes = 64
        self.conv1 = nn.Conv2d(3, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_layer(block, 64, blocks[0])
        self.layer2 = self._make_layer(block, 128, blocks[1], stride=2)
        self.layer3 = self._make_layer(block, 256, blocks[2], stride=2)
        self.layer4 = self._make_layer(block, 512, blocks[3], stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(512 * block.expansion, num_classes)
        self.stage_channels = (64, 64 * block.expansion, 128 * block.expansion,
                               256 * block.expansion, 512 * block.expansion)
        # torchvision's initialisation (He normal for convs, BN weight 1 / bias 0)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)

    def _make_layer(self, block, planes: int, n_blocks: int, stride: int = 1) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes * block.expansion:
            downsample = nn.Sequential(conv1x1(self.inplanes, planes * block.expansion, stride),
                                       nn.BatchNorm2d(planes * block.expansion))
        layers = [block(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes * block.expansion
        layers += [block(self.inplanes, planes) for _ in range(1, n_blocks)]
        return nn.Sequential(*layers)

    def freeze_classifier(self) -> ResNet:
        """``fc`` frozen (no gradient) for a ResNet used through :meth:`stages` only, where no loss
        reaches the classifier: DistributedDataParallel waits for a gradient of every trainable
        parameter and fails at the 2nd step otherwise. Kept, not dropped: released ``encoder.pth``
        files and fitted detectors hold its weights."""
        self.fc.requires_grad_(False)
        return self

    def stages(self, x: torch.Tensor) -> list[torch.Tensor]:
        """[stem, layer1, layer2, layer3, layer4] for an already-normalised (B, 3, H, W) input.

        stem = relu(bn1(conv1(x))) at H/2; layer1 at H/4 (after the max-pool) ... layer4 at H/32.
        """
        stem = self.relu(self.bn1(self.conv1(x)))
        x1 = self.layer1(self.maxpool(stem))
        x2 = self.layer2(x1)
        x3 = self.layer3(x2)
        x4 = self.layer4(x3)
        return [stem, x1, x2, x3, x4]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x4 = self.stages(x)[-1]
        return self.fc(torch.flatten(self.avgpool(x4), 1))
