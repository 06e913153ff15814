"""Actor and twin critics (flax linen) of DMfD.

State mode: actor MLP [D -> H -> H] and critics MLP [D + A -> H -> H -> 1], H = ``hidden_dim``
(1024 in the paper), activation tanh (paper) or relu / leaky_relu (the public code).

Image mode (asymmetric): the actor sees the image only, each critic its own image encoder plus the
reduced state and the action. Encoders (input uint8 [B, H, W, 3], divided by 255):

* ``"paper"``: 4 x Conv(32, 3x3, stride 1, VALID) + LeakyReLU, flattened (32x32 -> 24x24x32), then
  the 2 x H dense trunk (paper Sec. IV).
* ``"code"``: Conv(32, 3x3, stride 2) then 3 x Conv(32, 3x3, stride 1), LeakyReLU, flattened
  (32 -> 15 -> 13 -> 11 -> 9; 2592), Dense(feature_dim = 50) + LayerNorm + tanh (the public
  code's DrQ-style encoder, ~4x cheaper).
* ``"bc"``: Conv(64, 128, 256; 4x4, stride 2, pad 1) + tanh, flattened (32 -> 16 -> 8 -> 4; 4096): the
  reference's BC-image CNN (``run_bc.py``).

``AgentConfig.encoder_channels`` (default 32, the paper's) scales every encoder: the 32 filters above,
and the BC CNN's 64, 128, 256 as 2x, 4x, 8x of it (the probe tests run narrower ones on a CPU).

Actor head: mean = tanh(Dense(A)); state-independent log sigma = lo + (hi - lo) sigmoid(theta),
(lo, hi) = (-6, 0), theta initialised 0 (sigma_0 = e^-3); a = mean + sigma eps, no tanh on the
sample; the deterministic (evaluation) action is the mean.

``conv`` picks how the encoders' convolutions are computed, the same parameters either way: ``"xla"``
(``nn.Conv``, XLA's convolution) or ``"matmul"`` (:class:`MatmulConv`: the patches gathered by slicing,
then one matmul). Vmapped over the twin critics and the seeds, XLA's convolution becomes a grouped
convolution, which cuDNN runs with FFT and transposing kernels on a GPU; the matmul form stays one batched
GEMM but writes out its patches. experiments/results/bench_train_learner_*.json time both: the difference is
small, both updates being bound by the memory traffic of the encoders.

``dtype`` is the matmul/conv compute dtype (``bfloat16`` for mixed precision on a GPU) of the encoders
and the hidden layers; parameters and the output layers stay float32.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from ..types import Observation

ACTIVATIONS: dict[str, Callable] = {"tanh": nn.tanh, "relu": nn.relu, "leaky_relu": nn.leaky_relu}
ENCODERS = ("paper", "code", "bc")
CONVS = ("xla", "matmul")


class MatmulConv(nn.Module):
    """``nn.Conv``'s VALID or explicitly padded convolution with the same parameters (``kernel`` [kh, kw, C,
    F] and ``bias`` [F], same names, shapes and initialisers, so the two are interchangeable in one
    checkpoint), computed as the kh x kw strided slices of the input stacked on the channel axis (the
    patches, in the kernel's (kh, kw, C) order) times the kernel reshaped to [kh kw C, F]."""

    features: int
    kernel_size: tuple[int, int]
    strides: tuple[int, int] = (1, 1)
    padding: Any = "VALID"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        kh, kw = self.kernel_size
        sh, sw = self.strides
        c = x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (kh, kw, c, self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        if isinstance(self.padding, str) and self.padding != "VALID":
            raise ValueError(f"MatmulConv takes padding 'VALID' or ((top, bottom), (left, right)), "
                             f"got {self.padding!r}")
        if self.padding != "VALID":
            (pt, pb), (pl, pr) = self.padding
            x = jnp.pad(x, [(0, 0)] * (x.ndim - 3) + [(pt, pb), (pl, pr), (0, 0)])
        h, w = x.shape[-3], x.shape[-2]
        oh, ow = (h - kh) // sh + 1, (w - kw) // sw + 1
        patches = jnp.concatenate(
            [x[..., i:i + sh * (oh - 1) + 1:sh, j:j + sw * (ow - 1) + 1:sw, :] for i in range(kh) for j in range(kw)],
            axis=-1)
        y = jnp.dot(patches.astype(self.dtype), kernel.reshape(kh * kw * c, self.features).astype(self.dtype))
        return y + bias.astype(self.dtype)


def conv_layer(conv: str, features: int, kernel_size, strides, padding, dtype, name: str) -> nn.Module:
    """One encoder convolution, ``conv`` 'xla' (nn.Conv) or 'matmul' (MatmulConv), named as nn.Conv's
    automatic names would be so both give the same parameter tree."""
    if conv not in CONVS:
        raise ValueError(f"unknown conv {conv!r}; valid: {', '.join(CONVS)}")
    cls = nn.Conv if conv == "xla" else MatmulConv
    return cls(features, kernel_size, strides=strides, padding=padding, dtype=dtype, name=name)


class ImageEncoder(nn.Module):
    kind: str = "paper"
    channels: int = 32           # filters of each conv ("paper", "code"); "bc" widens 2x, 4x, 8x of it
    feature_dim: int = 50
    dtype: Any = jnp.float32
    conv: str = "xla"

    @nn.compact
    def __call__(self, image: jnp.ndarray) -> jnp.ndarray:
        x = image.astype(self.dtype) / 255.0
        if self.kind == "bc":
            for i, ch in enumerate((2 * self.channels, 4 * self.channels, 8 * self.channels)):
                x = jnp.tanh(conv_layer(self.conv, ch, (4, 4), (2, 2), ((1, 1), (1, 1)), self.dtype, f"Conv_{i}")(x))
            return x.reshape(x.shape[:-3] + (-1,))
        strides = (2, 1, 1, 1) if self.kind == "code" else (1, 1, 1, 1)
        for i, s in enumerate(strides):
            x = nn.leaky_relu(conv_layer(self.conv, self.channels, (3, 3), (s, s), "VALID", self.dtype, f"Conv_{i}")(x))
        x = x.reshape(x.shape[:-3] + (-1,))
        if self.kind == "code":
            x = nn.Dense(self.feature_dim, dtype=self.dtype)(x)
            x = jnp.tanh(nn.LayerNorm(dtype=jnp.float32)(x.astype(jnp.float32)))
        return x


class MLP(nn.Module):
    hidden_dim: int = 1024
    num_layers: int = 2
    activation: str = "tanh"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        act = ACTIVATIONS[self.activation]
        for _ in range(self.num_layers):
            x = act(nn.Dense(self.hidden_dim, dtype=self.dtype)(x))
        return x


OBS_NORM_MIN_STD = 0.01
"""Floor of the standardisation's std (the reduced states are in metres): a coordinate that barely moves
in the demos (a corner lying on the table) is not blown up into a huge input once the policy moves it."""


class StateNorm(nn.Module):
    """(x - mean) / std with mean and std in the ``obs_norm`` collection: constants set once from the
    demonstrations (:func:`set_state_norm`), saved with the parameters, never trained (stop_gradient; the
    actor's weight decay is masked to ``params``). Initialised to the identity."""

    @nn.compact
    def __call__(self, x):
        mean = self.variable("obs_norm", "mean", jnp.zeros, x.shape[-1:], jnp.float32)
        std = self.variable("obs_norm", "std", jnp.ones, x.shape[-1:], jnp.float32)
        return (x - jax.lax.stop_gradient(mean.value)) / jax.lax.stop_gradient(std.value)


def set_state_norm(variables, states: jnp.ndarray):
    """``variables`` (of an Actor or TwinCritic) with their ``obs_norm`` constants set to the mean and the
    (floored) std of ``states`` [N, D]; unchanged when the module has no StateNorm."""
    if "obs_norm" not in variables:
        return variables
    mean = jnp.mean(states, axis=0).astype(jnp.float32)
    std = jnp.maximum(jnp.std(states, axis=0), OBS_NORM_MIN_STD).astype(jnp.float32)
    return {**variables, "obs_norm": {"StateNorm_0": {"mean": mean, "std": std}}}


class Actor(nn.Module):
    """obs -> (mean [B, A], log_std [A]). Uses ``obs.image`` when ``use_image`` else ``obs.state``."""

    action_dim: int
    use_image: bool = False
    hidden_dim: int = 1024
    activation: str = "tanh"
    encoder: str = "paper"
    feature_dim: int = 50
    log_std_min: float = -6.0
    log_std_max: float = 0.0
    dtype: Any = jnp.float32
    obs_norm: bool = False
    encoder_channels: int = 32
    conv: str = "xla"

    @nn.compact
    def __call__(self, obs: Observation):
        if self.use_image:
            x = ImageEncoder(self.encoder, self.encoder_channels, self.feature_dim, self.dtype, self.conv)(obs.image)
        else:
            x = (StateNorm()(obs.state) if self.obs_norm else obs.state).astype(self.dtype)
        x = MLP(self.hidden_dim, 2, self.activation, self.dtype)(x)
        # the output layer computes in float32 whatever ``dtype`` (see the critic's)
        mean = jnp.tanh(nn.Dense(self.action_dim, dtype=jnp.float32)(x.astype(jnp.float32)))
        theta = self.param("log_std_theta", nn.initializers.zeros, (self.action_dim,), jnp.float32)
        log_std = self.log_std_min + (self.log_std_max - self.log_std_min) * nn.sigmoid(theta)
        return mean, log_std


CRITIC_INPUTS = ("image+state", "image", "state")


class Critic(nn.Module):
    """(obs, action) -> Q [B]. Image mode: concat(own encoder(image), state, action); ``inputs``
    drops the state ("image") or the image ("state") for the paper's critic-input ablation (Fig. 4)."""

    use_image: bool = False
    hidden_dim: int = 1024
    activation: str = "tanh"
    encoder: str = "paper"
    feature_dim: int = 50
    dtype: Any = jnp.float32
    inputs: str = "image+state"
    encoder_channels: int = 32
    conv: str = "xla"

    @nn.compact
    def __call__(self, obs: Observation, action: jnp.ndarray):
        image = self.use_image and self.inputs != "state"
        parts = [action.astype(self.dtype)]
        if not (image and self.inputs == "image"):
            parts = [obs.state.astype(self.dtype)] + parts
        if image:
            feat = ImageEncoder(self.encoder, self.encoder_channels, self.feature_dim, self.dtype, self.conv)(obs.image)
            parts = [feat.astype(self.dtype)] + parts
        x = MLP(self.hidden_dim, 2, self.activation, self.dtype)(jnp.concatenate(parts, axis=-1))
        # float32 output layer: Q runs to thousands (x50 rewards) and bfloat16's 8-bit mantissa would round
        # it to steps of 8-16 there, coarser than the advantages that AWAC's weights exp(A / 2) resolve
        return nn.Dense(1, dtype=jnp.float32)(x.astype(jnp.float32))[..., 0]


class TwinCritic(nn.Module):
    """Two independent critics (own parameters, own encoders) evaluated as one batched op:
    (obs, action) -> Q [2, B]."""

    use_image: bool = False
    hidden_dim: int = 1024
    activation: str = "tanh"
    encoder: str = "paper"
    feature_dim: int = 50
    dtype: Any = jnp.float32
    num_critics: int = 2
    inputs: str = "image+state"
    obs_norm: bool = False
    encoder_channels: int = 32
    conv: str = "xla"

    @nn.compact
    def __call__(self, obs: Observation, action: jnp.ndarray):
        if self.obs_norm:  # once for both critics, before the ensemble
            obs = obs.replace(state=StateNorm()(obs.state))
        ensemble = nn.vmap(Critic, variable_axes={"params": 0}, split_rngs={"params": True},
                           in_axes=None, out_axes=0, axis_size=self.num_critics)
        return ensemble(self.use_image, self.hidden_dim, self.activation, self.encoder, self.feature_dim,
                        self.dtype, self.inputs, self.encoder_channels, self.conv)(obs, action)
