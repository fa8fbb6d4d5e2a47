"""Temporally correlated ("coloured") exploration noise: standard-normal draws whose power spectrum is 1/f^β.

Why: white noise — a fresh draw every step, which is what Dreamer's action sampling and its additive
exploration noise are — averages out within a few steps, so a policy stuck pushing one way (cartpole's
saturated-action plateau) never swings the pole up by chance and the world model never sees the upright
states' reward. Pink noise (β = 1) keeps each step's marginal N(0, 1) but moves slowly, so deviations last
long enough to move the system (Eberhard et al. 2023, "Pink Noise Is All You Need: Colored Noise Exploration
in Deep Reinforcement Learning", ICLR; their default for continuous control). β = 0 is white noise, β = 2
red (Brownian-like) noise.

Each env has its own sequence, drawn whole for `length` steps by shaping Gaussian Fourier coefficients
(the construction of Timmer & König 1995, without the random amplitudes' second normalisation), and a new one
starts with every episode, so sequences never span an episode boundary.
"""

from __future__ import annotations

import numpy as np

from btrl.errors import ConfigError


def colored_noise(beta: float, shape: tuple[int, ...], length: int, rng: np.random.Generator) -> np.ndarray:
    """`shape` independent sequences (*shape, length) with power spectrum ∝ f^-β, each scaled to unit variance.

    The lowest frequency is 1 / length (the zero-frequency coefficient is dropped, so a sequence has no
    constant offset beyond what its finite length gives).
    """
    if beta < 0:
        raise ConfigError(f"noise colour β must be >= 0 (0 white, 1 pink, 2 red), got {beta}")
    if length < 2:
        raise ConfigError(f"coloured noise needs sequences of at least 2 steps, got {length}")
    freqs = np.fft.rfftfreq(length)  # (length // 2 + 1,), 0 .. 0.5
    scale = np.zeros_like(freqs)
    scale[1:] = freqs[1:] ** (-beta / 2.0)
    coeffs = (rng.standard_normal((*shape, len(freqs))) + 1j * rng.standard_normal((*shape, len(freqs)))) * scale
    weights = scale ** 2
    # x_t = (1/n)(2 Σ_k Re(c_k e^{2πikt/n}) [+ c_{n/2} (-1)^t]): each complex term adds 4 s_k² / n² of variance.
    if length % 2 == 0:
        coeffs[..., -1] = coeffs[..., -1].real  # the Nyquist coefficient of a real signal is real: s² / n²
        expected = (4 * weights[1:-1].sum() + weights[-1]) / length ** 2
    else:
        expected = 4 * weights[1:].sum() / length ** 2
    signal = np.fft.irfft(coeffs, n=length, axis=-1)
    # Scaled by the expected variance, so the marginal is N(0, 1) over sequences (not per sequence, which would
    # force every episode's noise to the same spread and centre it on its own mean).
    return (signal / np.sqrt(expected)).astype(np.float32)


class ColoredNoise:
    """Per-env coloured draws (N, dim): `sample()` advances every env one step, `reset(done)` restarts envs.

    A sequence of `length` steps is drawn for each env at the start of its episode; an episode longer than
    that continues with a fresh sequence.
    """

    def __init__(self, num_envs: int, dim: int, beta: float, length: int = 1000, seed: int | None = None):
        self.num_envs, self.dim, self.beta, self.length = num_envs, dim, float(beta), int(length)
        self.rng = np.random.default_rng(seed)
        self._buffer = colored_noise(self.beta, (num_envs, dim), self.length, self.rng)  # (N, dim, length)
        self._position = np.zeros(num_envs, np.int64)

    def sample(self) -> np.ndarray:
        """The current step's draws (N, dim) float32; every env moves on one step."""
        spent = self._position >= self.length
        if spent.any():
            self._redraw(spent)
        out = self._buffer[np.arange(self.num_envs), :, self._position]  # (N, dim)
        self._position += 1
        return out

    def reset(self, done: np.ndarray) -> None:
        """New sequences for the envs where `done` (N,) is true (their next episode starts)."""
        done = np.asarray(done, bool)
        if done.any():
            self._redraw(done)

    def _redraw(self, which: np.ndarray) -> None:
        self._buffer[which] = colored_noise(self.beta, (int(which.sum()), self.dim), self.length, self.rng)
        self._position[which] = 0

    def state_dict(self) -> dict:
        """Everything a resumed run needs to continue the same draws."""
        return {"rng": self.rng.bit_generator.state, "buffer": self._buffer.copy(), "position": self._position.copy()}

    def load_state_dict(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]
        self._buffer, self._position = np.array(state["buffer"]), np.array(state["position"])
