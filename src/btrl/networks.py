"""Networks: Dreamer v1's (convolutional encoder and decoder, plain MLP, Keras init) and DreamerV3's (normalised
encoder, decoder and MLPs, the LayerNorm GRU, symlog two-hot heads).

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


# ------------------------------------------------- DreamerV3 pieces (the v3 world model and behaviour share them)
def symlog(x: Tensor) -> Tensor:
    """sign(x) log(1 + |x|): compresses large magnitudes, ~identity near 0 (DreamerV3, eq. 1)."""
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: Tensor) -> Tensor:
    """Inverse of symlog: sign(x) (exp|x| − 1)."""
    return torch.sign(x) * torch.expm1(x.abs())


def two_hot(x: Tensor, bins: Tensor) -> Tensor:
    """Two-hot encoding (..., K) of x (...) over the sorted `bins` (K,): weights on the two nearest bins.

    The weights interpolate linearly, so Σ_k w_k b_k = x inside the range; values outside it go to the end
    bin. Same cases as 2023 `jaxutils.DiscDist.log_prob`.
    """
    k = bins.shape[0]
    x = x.clamp(bins[0], bins[-1])
    above = torch.searchsorted(bins, x.contiguous(), right=True).clamp(1, k - 1)  # first bin > x (or the last)
    below = above - 1
    lo, hi = bins[below], bins[above]
    w_above = ((x - lo) / (hi - lo)).clamp(0, 1)
    target = torch.zeros(*x.shape, k, dtype=x.dtype, device=x.device)
    target.scatter_(-1, below.unsqueeze(-1), (1 - w_above).unsqueeze(-1))
    target.scatter_add_(-1, above.unsqueeze(-1), w_above.unsqueeze(-1))
    return target


def norm_mlp(in_dim: int, out_dim: int, units: int, layers: int, out_scale: float = 1.0) -> nn.Sequential:
    """`layers` × (Linear, LayerNorm, SiLU), then a linear output whose Glorot weights are × out_scale."""
    blocks: list[nn.Module] = []
    dim = in_dim
    for _ in range(layers):
        blocks += [nn.Linear(dim, units), nn.LayerNorm(units), nn.SiLU()]
        dim = units
    blocks.append(nn.Linear(dim, out_dim))
    for module in blocks:
        if isinstance(module, nn.Linear):  # DreamerV3's fan-avg init; zero biases
            nn.init.xavier_uniform_(module.weight)
            nn.init.zeros_(module.bias)
    with torch.no_grad():
        blocks[-1].weight.mul_(out_scale)
    return nn.Sequential(*blocks)


CRITIC_TWOHOTS = ("symlog", "symexp")


class TwoHotHead(nn.Module):
    """A scalar (the critic's value, the v3 world model's reward) as a softmax over `bins` two-hot bins, laid
    out one of two ways (`twohot`):

    - "symlog" (2023 `jaxutils.DiscDist`): bins equally spaced in symlog(value) over [-20, 20], the target
      two-hot encoded in symlog space, the prediction symexp of the expected bin. That is symexp(E[symlog G]),
      below E[G] whenever the distribution is spread (Jensen): 28.8 for an even bet on returns of 10 and 80.
    - "symexp" (HEAD `embodied/jax/heads.py` symexp_twohot, `outs.TwoHot`): bins at symexp of an equally
      spaced half-grid over [-20, 0], mirrored, so they are dense near 0 and sparse far out; the target is
      two-hot encoded in raw value and the prediction is the expected bin itself, the distribution's mean
      (45.0 for that bet).
    """

    def __init__(self, feat_dim: int, units: int = 400, layers: int = 3, bins: int = 255, twohot: str = "symlog"):
        super().__init__()
        if bins < 2:
            raise ConfigError(f"bins must be at least 2, got {bins}")
        if twohot not in CRITIC_TWOHOTS:
            raise ConfigError(f"the two-hot layout (behavior.critic_twohot) must be one of "
                              f"{', '.join(CRITIC_TWOHOTS)}, got {twohot!r}")
        self.twohot = twohot
        # Zero output layer: uniform probabilities, and a prediction of exactly 0 by symmetry (outscale 0.0).
        self.net = norm_mlp(feat_dim, bins, units, layers, out_scale=0.0)
        if twohot == "symlog":
            grid = torch.linspace(-20.0, 20.0, bins)
            # Exactly antisymmetric (linspace's middle bin is 7e-8, not 0), as HEAD builds its bins from one half.
            self.register_buffer("bins", (grid - grid.flip(0)) / 2)
        else:
            # HEAD's construction: an odd count has one bin at 0, an even count two.
            half = symexp(torch.linspace(-20.0, 0.0, (bins - 1) // 2 + 1 if bins % 2 else bins // 2))
            other = -half[:-1].flip(0) if bins % 2 else -half.flip(0)
            self.register_buffer("bins", torch.cat([half, other]))

    def logits(self, feat: Tensor) -> Tensor:
        """Logits (..., K) over the bins, float32 also under autocast."""
        return self.net(feat).float()

    def forward(self, feat: Tensor) -> Tensor:
        """Value of feat (..., F) -> (...): the expected bin, through symexp for symlog bins."""
        return self.predict(self.logits(feat))

    def predict(self, logits: Tensor) -> Tensor:
        """The prediction (...) of logits (..., K) over the bins (what forward returns)."""
        probs = logits.softmax(-1)
        # Summed from the middle outwards, so uniform probabilities over symmetric bins give exactly 0
        # (a plain left-to-right sum leaves ~1e-7; HEAD outs.TwoHot.pred).
        half, odd = divmod(len(self.bins), 2)
        inner = probs[..., :half] * self.bins[:half]
        outer = probs[..., half + odd:] * self.bins[half + odd:]
        expected = (inner.flip(-1) + outer).sum(-1)  # the middle bin (odd K) is 0
        return symexp(expected) if self.twohot == "symlog" else expected

    def loss(self, feat: Tensor, target: Tensor) -> Tensor:
        """Cross-entropy (...,) of the prediction at feat against the two-hot target."""
        return self.cross_entropy(self.logits(feat), target)

    def cross_entropy(self, logits: Tensor, target: Tensor) -> Tensor:
        """Cross-entropy (...,) of `logits` (..., K) against the two-hot encoding of target (detached): of
        symlog(target) for symlog bins, of target itself for symexp bins."""
        target = target.detach().float()
        target = two_hot(symlog(target) if self.twohot == "symlog" else target, self.bins)
        return -(target * logits.log_softmax(-1)).sum(-1)


class ChannelNorm(nn.LayerNorm):
    """LayerNorm over the channels of an image batch (N, C, H, W), as DreamerV3 normalises its convolutions."""

    def forward(self, x: Tensor) -> Tensor:
        # (N, H, W, C) is a free view of a channels_last tensor, and normalising its last dim is one kernel.
        return super().forward(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


class NormConvEncoder(nn.Module):
    """DreamerV3's encoder: four k4 s2 convolutions (depth × 1, 2, 4, 8), each with ChannelNorm and SiLU,
    halving the image to size/16 (64 px -> 4 × 4): (..., C, H, W) -> (..., out_dim)."""

    def __init__(self, depth: int = 32, in_channels: int = 3, size: int = 64) -> None:
        super().__init__()
        _check_positive(depth=depth, in_channels=in_channels, size=size)
        if size % 16:
            raise ConfigError(f"NormConvEncoder: image size must be a multiple of 16, got {size}")
        channels = [in_channels, depth, 2 * depth, 4 * depth, 8 * depth]
        layers: list[nn.Module] = []
        for c_in, c_out in itertools.pairwise(channels):
            # No bias, as DreamerV3's convolutions before a norm (the norm's own shift stands in for it).
            layers += [nn.Conv2d(c_in, c_out, 4, stride=2, padding=1, bias=False), ChannelNorm(c_out), nn.SiLU()]
        self.net = nn.Sequential(*layers)
        self.in_channels, self.size = in_channels, size
        self.out_dim = 8 * depth * (size // 16) ** 2
        self.to(memory_format=torch.channels_last)

    def forward(self, obs: Tensor) -> Tensor:
        """Embed images (..., C, H, W) in [-0.5, 0.5] as (..., out_dim)."""
        assert obs.shape[-3:] == (self.in_channels, self.size, self.size), obs.shape
        lead = obs.shape[:-3]
        x = obs.reshape(-1, *obs.shape[-3:]).contiguous(memory_format=torch.channels_last)  # (N, C, H, W)
        return self.net(x).reshape(*lead, self.out_dim)  # (..., E)


class NormConvDecoder(nn.Module):
    """DreamerV3's decoder: a linear layer to (8·depth, size/16, size/16), then four k4 s2 transposed
    convolutions back to the image, ChannelNorm and SiLU after all but the last: feat (..., F) -> (..., C, H, W)."""

    def __init__(self, feat_dim: int, depth: int = 32, out_channels: int = 3, size: int = 64) -> None:
        super().__init__()
        _check_positive(feat_dim=feat_dim, depth=depth, out_channels=out_channels, size=size)
        if size % 16:
            raise ConfigError(f"NormConvDecoder: image size must be a multiple of 16, got {size}")
        self.side = size // 16
        self.fc = nn.Linear(feat_dim, 8 * depth * self.side ** 2)
        channels = [8 * depth, 4 * depth, 2 * depth, depth]
        layers: list[nn.Module] = []
        for c_in, c_out in itertools.pairwise(channels):
            layers += [nn.ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1, bias=False), ChannelNorm(c_out),
                       nn.SiLU()]
        layers.append(nn.ConvTranspose2d(depth, out_channels, 4, stride=2, padding=1))
        self.net = nn.Sequential(*layers)
        self.feat_dim, self.depth = feat_dim, depth
        self.out_shape = (out_channels, size, size)
        self.to(memory_format=torch.channels_last)

    def forward(self, feat: Tensor) -> Tensor:
        """Decode features (..., F) into mean images (..., C, H, W)."""
        assert feat.shape[-1] == self.feat_dim, feat.shape
        lead = feat.shape[:-1]
        x = self.fc(feat.reshape(-1, self.feat_dim)).view(-1, 8 * self.depth, self.side, self.side)
        x = self.net(x.contiguous(memory_format=torch.channels_last))  # (N, C, H, W)
        assert x.shape[1:] == self.out_shape, x.shape
        return x.reshape(*lead, *self.out_shape)


class LayerNormGRUCell(nn.Module):
    """DreamerV3's GRU: one bias-free linear layer on [x, h] for the three gates, LayerNorm over them, and an
    update gate biased by -1, so a fresh cell keeps about 73% of its state each step: (N, I), (N, H) -> (N, H)."""

    def __init__(self, input_size: int, hidden_size: int, update_bias: float = -1.0) -> None:
        super().__init__()
        _check_positive(input_size=input_size, hidden_size=hidden_size)
        self.linear = nn.Linear(input_size + hidden_size, 3 * hidden_size, bias=False)
        self.norm = nn.LayerNorm(3 * hidden_size)
        self.input_size, self.hidden_size, self.update_bias = input_size, hidden_size, update_bias

    def forward(self, x: Tensor, h: Tensor) -> Tensor:
        """The next state (N, H) from input x (N, I) and state h (N, H)."""
        parts = self.norm(self.linear(torch.cat([x, h], -1)))  # (N, 3H)
        reset, cand, update = parts.chunk(3, -1)
        reset = torch.sigmoid(reset)
        cand = torch.tanh(reset * cand)
        update = torch.sigmoid(update + self.update_bias)
        return update * cand + (1 - update) * h
