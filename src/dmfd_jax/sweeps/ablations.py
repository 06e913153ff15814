"""The paper's ablations (Fig. 4) as named configurations of DMfD, run by the same sweep machinery.

An ablation is DMfD with a few fields of :class:`~dmfd_jax.training.config.TrainConfig` and
:class:`~dmfd_jax.agents.dmfd.AgentConfig` replaced. Names are what ``--methods`` accepts next to
the algorithm names; a *panel* name (one sub-figure of Fig. 4) stands for all of its variants:

| panel (Fig. 4)     | obs   | variants                                         | knob                       |
|--------------------|-------|--------------------------------------------------|----------------------------|
| entropy (4a)       | state | entropy_on (w_E 0.1), entropy_off (w_E 0)        | AgentConfig.entropy_weight |
| rsi_state (4b)     | state | rsi_0, rsi_p (0.2 state / 0.3 image), rsi_100    | TrainConfig.rsi_prob       |
| rsi_image (4c)     | image | same variants as rsi_state                       | TrainConfig.rsi_prob       |
| random_crop (4d)   | image | crop_on (pad 2), crop_off (pad 0)                | TrainConfig.crop_pad       |
| dataset_size (4e)  | image | demos_1000, demos_4000, demos_8000, demos_100x80 | demo_episodes, demo_copies |
| critic_inputs (4f) | image | critic_image, critic_state, critic_image_state   | AgentConfig.critic_inputs  |

obs: the observations the paper used; it runs them all on Straighten Rope, 3 seeds each (Sec. V-C).
The variant that equals the DMfD default (entropy_on, rsi_p, crop_on, demos_8000, critic_image_state)
is listed in its panel so that a panel's plot is complete; the sweep trains configurations that
resolve equal only once.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from ..training.config import TrainConfig


@dataclasses.dataclass(frozen=True)
class Ablation:
    """One variant of DMfD. ``train`` / ``agent``: fields of TrainConfig / AgentConfig replaced
    (``None`` restores the preset's value)."""

    name: str
    panel: str
    label: str
    """Legend text (the paper's wording where it has one)."""
    train: tuple[tuple[str, Any], ...] = ()
    agent: tuple[tuple[str, Any], ...] = ()
    image_only: bool = False
    """The knob only exists for image observations (crop, critic inputs): state mode is an error."""
    demo_episodes: int | None = None
    """Expert episodes of the dataset-size variants (scaled by ``demo_scale`` in :func:`apply_ablation`)."""


def _abl(name, panel, label, train=None, agent=None, image_only=False, demo_episodes=None) -> Ablation:
    return Ablation(name=name, panel=panel, label=label, train=tuple((train or {}).items()),
                    agent=tuple((agent or {}).items()), image_only=image_only, demo_episodes=demo_episodes)


ABLATIONS: dict[str, Ablation] = {a.name: a for a in (
    _abl("entropy_on", "entropy", "with entropy regularisation (w_E 0.1)", agent={"entropy_weight": 0.1}),
    _abl("entropy_off", "entropy", "without entropy regularisation (w_E 0)", agent={"entropy_weight": 0.0}),
    _abl("rsi_0", "rsi", "RSI+IR 0%", train={"rsi_prob": 0.0}),
    # None: the preset's probability (0.2 state, 0.3 image), the paper's p_RSI
    _abl("rsi_p", "rsi", "RSI+IR p (0.2 state / 0.3 image)", train={"rsi_prob": None}),
    _abl("rsi_100", "rsi", "RSI+IR 100%", train={"rsi_prob": 1.0}),
    _abl("crop_on", "random_crop", "random crop (pad 2)", train={"crop_pad": 2}, image_only=True),
    _abl("crop_off", "random_crop", "no random crop", train={"crop_pad": 0}, image_only=True),
    _abl("demos_1000", "dataset_size", "1000 episodes", demo_episodes=1000),
    _abl("demos_4000", "dataset_size", "4000 episodes", demo_episodes=4000),
    _abl("demos_8000", "dataset_size", "8000 episodes", demo_episodes=8000),
    # the paper's "100 episodes*": 100 episodes copied 80 times fill the buffer like 8000 would
    _abl("demos_100x80", "dataset_size", "100 episodes x 80 copies", train={"demo_copies": 80}, demo_episodes=100),
    _abl("critic_image", "critic_inputs", "critic: image", agent={"critic_inputs": "image"}, image_only=True),
    _abl("critic_state", "critic_inputs", "critic: state", agent={"critic_inputs": "state"}, image_only=True),
    _abl("critic_image_state", "critic_inputs", "critic: image + state", agent={"critic_inputs": "image+state"},
         image_only=True),
)}


@dataclasses.dataclass(frozen=True)
class Panel:
    """One sub-figure of the paper's Fig. 4: which variants, on which observations."""

    name: str
    figure: str
    obs_mode: str
    variants: tuple[str, ...]


_RSI = ("rsi_0", "rsi_p", "rsi_100")
PANELS: dict[str, Panel] = {p.name: p for p in (
    Panel("entropy", "Fig. 4a", "state", ("entropy_on", "entropy_off")),
    Panel("rsi_state", "Fig. 4b", "state", _RSI),
    Panel("rsi_image", "Fig. 4c", "image", _RSI),
    Panel("random_crop", "Fig. 4d", "image", ("crop_on", "crop_off")),
    Panel("dataset_size", "Fig. 4e", "image", ("demos_1000", "demos_4000", "demos_8000", "demos_100x80")),
    Panel("critic_inputs", "Fig. 4f", "image", ("critic_image", "critic_state", "critic_image_state")),
)}
assert all(v in ABLATIONS for p in PANELS.values() for v in p.variants)

ABLATION_ENV = "straighten_rope"  # the paper's ablations all run on Straighten Rope
ABLATION_SEEDS = 3  # "We test our ablations over 3 seeds each"


def scaled_episodes(episodes: int, demo_scale: float) -> int:
    """A dataset size times ``demo_scale`` (>= 1 episode): lets CPU budgets keep the sizes' ratios."""
    return max(1, int(round(episodes * demo_scale)))


def apply_ablation(config: TrainConfig, ablation: str | Ablation, demo_scale: float = 1.0) -> TrainConfig:
    """``config`` (unresolved) turned into the ablation's variant of DMfD: algo 'dmfd' and the
    ablation's fields replaced (they win over the same fields in ``config``). One-line ValueError
    for an unknown name or an image-only ablation on state observations."""
    a = ABLATIONS[ablation] if isinstance(ablation, str) and ablation in ABLATIONS else ablation
    if not isinstance(a, Ablation):
        raise ValueError(f"unknown ablation {ablation!r}; valid: {', '.join(ABLATIONS)}")
    if a.image_only and config.obs_mode != "image":
        raise ValueError(f"ablation {a.name!r} changes how images are used: it needs obs_mode 'image'")
    if not demo_scale > 0:
        raise ValueError(f"demo_scale must be > 0, got {demo_scale}")
    train = dict(a.train)
    if a.demo_episodes is not None:
        train["demo_episodes"] = scaled_episodes(a.demo_episodes, demo_scale)
    agent = dataclasses.replace(config.agent, **dict(a.agent))
    return dataclasses.replace(config, algo="dmfd", agent=agent, **train)


def expand(names) -> list[str]:
    """Panel names replaced by their variants (order kept, duplicates dropped)."""
    out: list[str] = []
    for n in names:
        for v in PANELS[n].variants if n in PANELS else (n,):
            if v not in out:
                out.append(v)
    return out
