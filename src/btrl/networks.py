"""Dreamer v1 networks: the convolutional encoder and decoder, a plain MLP, and Keras's initialisation.

Shared by the world model, the objectives and the behaviour learner, so it sits below all three.
"""

from __future__ import annotations

import itertools

import torch
from torch import Tensor, nn

from btrl.errors import ConfigError

# Transposed-conv kernels (stride 2) that grow a 1x1 map to the output size: Dreamer v1's for 64 px,
# and a four-layer equivalent for 32 px (1 -> 3 -> 7 -> 15 -> 32).
_DECODER_KERNELS = {64: (5, 5, 6, 6), 32: (3, 3, 3, 4)}


def _check_positive(**values: float) -> None:
    """Raise ConfigError naming the first non-positive value."""
    for name, value in values.items():
        if value <= 0:
            raise ConfigError(f"{name} must be positive, got {value}")


def keras_init_(module: nn.Module) -> None:
    """Keras defaults, as Dreamer v1 was trained with: Glorot-uniform kernels, orthogonal recurrent, zero biases.

    PyTorch's default (Kaiming-uniform with a=sqrt(5)) shrinks ReLU activations layer by layer, which leaves
    the embedding nearly constant across frames at initialisation: bad for the contrastive objectives.
    Apply with `model.apply(keras_init_)`.
    """
    if isinstance(module, (nn.Linear, nn.Conv2d, nn.ConvTranspose2d)):
        nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.GRUCell):
        for weight, init in ((module.weight_ih, nn.init.xavier_uniform_), (module.weight_hh, nn.init.orthogonal_)):
            for gate in weight.data.chunk(3, 0):  # reset, update, new: one matrix each, as Keras initialises them
                init(gate)
        for bias in (module.bias_ih, module.bias_hh):
            if bias is not None:
                nn.init.zeros_(bias)


class ConvEncoder(nn.Module):
    """Four k4 s2 ReLU convolutions (Dreamer v1): (..., C, H, W) -> (..., out_dim)."""

    def __init__(self, depth: int = 32, in_channels: int = 3, size: int = 64) -> None:
        super().__init__()
        _check_positive(depth=depth, in_channels=in_channels, size=size)
        # Dreamer v1 uses no padding (64 -> 31 -> 14 -> 6 -> 2); that leaves nothing of a 32 px image,
        # so smaller inputs get padding 1 (32 -> 16 -> 8 -> 4 -> 2).
        padding = 0 if size >= 64 else 1
        channels = [in_channels, depth, 2 * depth, 4 * depth, 8 * depth]
        layers: list[nn.Module] = []
        side = size
        # In-place ReLU is safe after a convolution (its backward needs the input, not the output) and saves
        # a large allocation per layer.
        for c_in, c_out in itertools.pairwise(channels):
            layers += [nn.Conv2d(c_in, c_out, 4, stride=2, padding=padding), nn.ReLU(inplace=True)]
            side = (side + 2 * padding - 4) // 2 + 1
        if side < 1:
            raise ConfigError(f"ConvEncoder: image size {size} is too small for four stride-2 convolutions")
        self.net = nn.Sequential(*layers)
        self.in_channels = in_channels
        self.size = size
        self.out_dim = 8 * depth * side * side
        # NHWC runs the CPU (oneDNN) convolutions faster than NCHW; see benchmarks/bench_model.py.
        self.to(memory_format=torch.channels_last)

    def forward(self, obs: Tensor) -> Tensor:
        """Embed images (..., C, H, W) in [-0.5, 0.5] as (..., out_dim)."""
        assert obs.shape[-3:] == (self.in_channels, self.size, self.size), obs.shape
        lead = obs.shape[:-3]
        x = obs.reshape(-1, *obs.shape[-3:]).contiguous(memory_format=torch.channels_last)  # (N, C, H, W)
        x = self.net(x)  # (N, 8d, h, w)
        return x.reshape(*lead, self.out_dim)  # (..., E)


class ConvDecoder(nn.Module):
    """Dreamer v1 transposed-conv decoder: feat (..., F) -> mean image (..., C, size, size)."""

    def __init__(self, feat_dim: int, depth: int = 32, out_channels: int = 3, size: int = 64) -> None:
        super().__init__()
        _check_positive(feat_dim=feat_dim, depth=depth, out_channels=out_channels)
        if size not in _DECODER_KERNELS:
            raise ConfigError(f"ConvDecoder: size must be one of {sorted(_DECODER_KERNELS)}, got {size}")
        k = _DECODER_KERNELS[size]
        self.fc = nn.Linear(feat_dim, 32 * depth)
        self.net = nn.Sequential(
            nn.ConvTranspose2d(32 * depth, 4 * depth, k[0], stride=2), nn.ReLU(),
            nn.ConvTranspose2d(4 * depth, 2 * depth, k[1], stride=2), nn.ReLU(),
            nn.ConvTranspose2d(2 * depth, depth, k[2], stride=2), nn.ReLU(),
            nn.ConvTranspose2d(depth, out_channels, k[3], stride=2),
        )
        self.feat_dim = feat_dim
        self.out_shape = (out_channels, size, size)
        self.to(memory_format=torch.channels_last)

    def forward(self, feat: Tensor) -> Tensor:
        """Decode features (..., F) into mean images (..., C, H, W)."""
        assert feat.shape[-1] == self.feat_dim, feat.shape
        lead = feat.shape[:-1]
        x = self.fc(feat.reshape(-1, self.feat_dim))  # (N, 32d)
        # The first transposed conv sees a 1×1 input, so it is a matmul with its weight (32d, 4d·k·k): the same
        # numbers, 8× (float32) to 60× (bf16) faster on CPU than oneDNN's deconvolution of a 1×1 image.
        first = self.net[0]
        k = first.kernel_size[0]
        x = (x @ first.weight.flatten(1)).view(-1, first.out_channels, k, k)  # (N, 4d, k, k)
        x = (x + first.bias.view(-1, 1, 1).to(x.dtype)).contiguous(memory_format=torch.channels_last)
        x = self.net[1:](x)  # (N, C, H, W)
        assert x.shape[1:] == self.out_shape, x.shape
        return x.reshape(*lead, *self.out_shape)


class MLP(nn.Sequential):
    """`layers` hidden Dense(units) layers with `act`, then a linear output layer (`out_act`: act on it too)."""

    def __init__(self, in_dim: int, out_dim: int, units: int, layers: int,
                 act: type[nn.Module] = nn.ELU, out_act: bool = False) -> None:
        _check_positive(in_dim=in_dim, out_dim=out_dim, units=units)
        if layers < 0:
            raise ConfigError(f"MLP layers must be >= 0, got {layers}")
        modules: list[nn.Module] = []
        dim = in_dim
        for _ in range(layers):
            modules += [nn.Linear(dim, units), act()]
            dim = units
        modules.append(nn.Linear(dim, out_dim))
        if out_act:
            modules.append(act())
        super().__init__(*modules)
        self.in_dim = in_dim
        self.out_dim = out_dim
