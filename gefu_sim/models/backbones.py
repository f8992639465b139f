"""Image backbones from torchvision: (module → pooled features (B, width), width).

ResNets (the paper's): resnet18 / resnet34 / resnet50, optionally with ImageNet weights the user
supplies, and optionally dilated in their last stage (Xu et al.'s fully convolutional encoder
keeps the last stage's resolution). Transformers (the paper's future work): `vit_b_16` (at 224,
torchvision's ViT-B/16), `swin_t` (any input size), and `vit_tiny`, a small VisionTransformer
configured through torchvision's own class so that it trains on a CPU in the quick profile.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torchvision
from torch import nn

from gefu_sim.config import ConfigError
from gefu_sim.models.profiles import BACKBONES, RESNETS

# vit_tiny: 8-px patches of a 64-px input (64 tokens), 6 layers of width 192 with 3 heads: DeiT-Ti's
# width and heads, half its depth (a few minutes per epoch on 2 cores at the quick profile's size).
VIT_TINY = {"patch_size": 8, "num_layers": 6, "num_heads": 3, "hidden_dim": 192, "mlp_dim": 768}
VIT_B_16_SIZE = 224  # torchvision's vit_b_16 position embedding is built for 224 × 224
# Transformers train at 0.3× a profile's learning rate: at the quick profile's 1e-3, Adam drove
# vit_tiny to the label mean on a 16-sample overfitting test (loss 0.378 → 0.377 in 150 steps),
# while 3e-4 fitted it (0.41 → 6e-6), as ViT practice (lower rates than for ResNets) expects.
LR_SCALE = {"vit_tiny": 0.3, "vit_b_16": 0.3, "swin_t": 0.3}


def learning_rate(backbone: str, profile_lr: float) -> float:
    """The learning rate a backbone trains at under a profile's rate."""
    return profile_lr * LR_SCALE.get(backbone, 1.0)


def load_imagenet_weights(model: nn.Module, path: str | Path) -> None:
    """Initialise a torchvision ResNet from a user-supplied ImageNet state dict (.pth from
    torchvision's model zoo, or .safetensors). Loaded with weights_only (no code execution);
    the classifier `fc.*` is dropped."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: ImageNet weights file not found")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path))
        else:  # weights_only: a pickled object other than tensors is refused, never run
            state = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(state, dict):
            raise TypeError(f"a {type(state).__name__}, not a state dict")
    except Exception as exc:  # truncated files, foreign pickles, safetensors' own error types
        import pickle

        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if isinstance(exc, pickle.UnpicklingError):  # torch's text goes on to suggest weights_only=False
            first = "a pickle holding more than tensors, refused: loading it could run code"
        raise ValueError(f"{path}: not a readable .pth/.safetensors state dict ({first[:200]}); pass torchvision's "
                         f"ImageNet weights file") from None
    state = {k: v for k, v in state.items() if not k.startswith(("fc.", "heads.", "head."))}
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith(("fc.", "heads.", "head."))]
    if missing or unexpected:
        raise ValueError(f"{path}: does not match {type(model).__name__} (missing {missing[:3]}, unexpected {unexpected[:3]})")


def input_size_for(backbone: str, size: int) -> int:
    """The square input a backbone takes when the profile asks for `size`: ViT-B/16's position
    embedding fixes 224; the others take the profile's size."""
    return VIT_B_16_SIZE if backbone == "vit_b_16" else size


def resnet(name: str, imagenet_weights: str | Path | None = None, dilate_last: bool = False) -> nn.Module:
    if name not in RESNETS:
        raise ConfigError(f"unknown ResNet {name!r}; choose one of {', '.join(RESNETS)}")
    net = getattr(torchvision.models, name)(weights=None)
    if imagenet_weights:
        load_imagenet_weights(net, imagenet_weights)
    if dilate_last:
        dilate_last_stage(net)
    return net


def dilate_last_stage(net: nn.Module) -> None:
    """Trade layer4's stride 2 for dilation 2, in place (the fully convolutional encoder of Xu et
    al., after DeepLab): output stride 16 instead of 32, same weights. As torchvision does for
    Bottleneck ResNets (`replace_stride_with_dilation`, which refuses BasicBlock ones): the first
    block's 3×3 convolution keeps dilation 1 and loses its stride, every later 3×3 convolution
    gets dilation 2 and padding 2, the shortcut's 1×1 convolution loses its stride."""
    first = True
    for block in net.layer4:
        for conv in (m for m in block.modules() if isinstance(m, nn.Conv2d)):
            conv.stride = (1, 1)
            if conv.kernel_size == (3, 3):
                if not first:
                    conv.dilation, conv.padding = (2, 2), (2, 2)
                first = False


def adapt_first_conv(conv: nn.Conv2d, in_channels: int) -> nn.Conv2d:
    """The first convolution for `in_channels` inputs (the voxel grid's 5 bins) instead of RGB:
    each new input channel gets the mean of the RGB kernels, scaled by 3/C so that a constant
    image gives the same response (timm's adapt_input_conv rule; with ImageNet weights it keeps
    their edge filters, with random ones it keeps the initialisation's scale)."""
    if in_channels == conv.in_channels:
        return conv
    new = nn.Conv2d(in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding, conv.dilation,
                    bias=conv.bias is not None)
    with torch.no_grad():
        mean = conv.weight.mean(dim=1, keepdim=True)
        new.weight.copy_(mean.repeat(1, in_channels, 1, 1) * (conv.in_channels / in_channels))
        if conv.bias is not None:
            new.bias.copy_(conv.bias)
    return new


def trunk(name: str, imagenet_weights: str | Path | None = None, input_size: int = 224,
          dilate_last: bool = False, in_channels: int = 3) -> tuple[nn.Module, int]:
    """A backbone without its classifier: (module (B, C, S, S) → (B, width), width); C = 3
    but for the temporal event inputs (gefu_sim.sensors.inputs.CHANNELS)."""
    net, width = _trunk(name, imagenet_weights, input_size, dilate_last)
    if in_channels != 3:
        if name in RESNETS:
            net.conv1 = adapt_first_conv(net.conv1, in_channels)
        elif name == "swin_t":
            net.features[0][0] = adapt_first_conv(net.features[0][0], in_channels)
        else:
            net.conv_proj = adapt_first_conv(net.conv_proj, in_channels)
    return net, width


def _trunk(name: str, imagenet_weights: str | Path | None, input_size: int, dilate_last: bool) -> tuple[nn.Module, int]:
    if name not in BACKBONES:
        raise ConfigError(f"unknown backbone {name!r}; choose one of {', '.join(BACKBONES)}")
    if name in RESNETS:
        net = resnet(name, imagenet_weights, dilate_last)
        width = net.fc.in_features
        net.fc = nn.Identity()  # torchvision's forward already pools (AdaptiveAvgPool2d) and flattens
        return net, width
    if dilate_last:
        raise ConfigError(f"{name} has no convolutional last stage to dilate; Xu et al.'s encoder is a ResNet")
    if name == "swin_t":
        net = torchvision.models.swin_t(weights=None)
        width = net.head.in_features
        net.head = nn.Identity()  # forward: features → norm → permute → avgpool → flatten → head
    else:
        if name == "vit_tiny":
            if input_size % VIT_TINY["patch_size"]:
                raise ConfigError(f"vit_tiny needs an input size divisible by {VIT_TINY['patch_size']}, got {input_size}")
            net = torchvision.models.VisionTransformer(image_size=input_size, **VIT_TINY)
        else:
            if input_size != VIT_B_16_SIZE:
                raise ConfigError(f"vit_b_16 takes {VIT_B_16_SIZE}×{VIT_B_16_SIZE} inputs, got {input_size}")
            net = torchvision.models.vit_b_16(weights=None)
        width = net.hidden_dim
        net.heads = nn.Identity()  # forward returns the class token's features
    if imagenet_weights:
        load_imagenet_weights(net, imagenet_weights)
    return net, width


class ResNetStem(nn.Module):
    """A ResNet through `layer2` (stride 8): the first half of `mid` fusion's two branches."""

    def __init__(self, name: str, imagenet_weights: str | Path | None = None) -> None:
        super().__init__()
        net = resnet(name, imagenet_weights)
        self.body = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2)
        self.channels = net.layer2[-1].conv3.out_channels if hasattr(net.layer2[-1], "conv3") \
            else net.layer2[-1].conv2.out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


class ResNetTail(nn.Module):
    """A ResNet's `layer3`, `layer4` and pooling (the shared second half of `mid` fusion)."""

    def __init__(self, name: str, imagenet_weights: str | Path | None = None) -> None:
        super().__init__()
        net = resnet(name, imagenet_weights)
        self.body = nn.Sequential(net.layer3, net.layer4, nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.width = net.fc.in_features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)
