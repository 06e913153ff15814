"""The agent's hyper-parameters (:class:`AgentConfig`) and the ALGO presets (``PRESETS``, ``BASELINES``,
``ALGOS``) with their resolution; :mod:`.dmfd`'s docstring tables what each preset sets.

Preset values fill the fields left ``None`` (the only "unset"): a value set explicitly, even the paper's
default, always wins over a preset.
"""

from __future__ import annotations

import dataclasses

from .networks import ACTIVATIONS, CONVS, CRITIC_INPUTS, ENCODERS


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Agent hyper-parameters. A field left ``None`` is unset: :func:`resolve_agent_config` fills it from the
    ALGO preset (and its per-environment values), then the budget's agent values, then ``AGENT_DEFAULTS``
    (the paper's values, named in each field's docstring). A value set here always wins."""

    hidden_dim: int | None = None
    """Width of the two hidden dense layers of the actor and the critics (paper: 1024)."""
    activation: str | None = None
    """Activation of the dense layers: tanh (paper), relu (public code, state) or leaky_relu (code, image)."""
    encoder: str | None = None
    """Image encoder: 'paper' (4 conv 3x3/32/stride 1, flattened) or 'code' (conv stride 2 first, 50-d LN+tanh)."""
    feature_dim: int | None = None
    """Feature size of the 'code' image encoder."""
    encoder_channels: int | None = None
    """Filters of each conv layer of the 'paper' and 'code' image encoders (paper: 32); the 'bc' CNN's three
    layers have 2x, 4x and 8x as many (the reference's 64, 128, 256 at 32)."""
    conv: str | None = None
    """How the image encoders convolve, the same parameters and function either way: 'xla' (XLA's
    convolution; the default) or 'matmul' (the patches by slicing, then one matmul: vmapped over the twin
    critics and the seeds a batched GEMM, where XLA's becomes a grouped convolution that cuDNN runs with FFT
    kernels on a GPU; the README's trainer benchmark times both, a small difference). The two round
    differently, so a run is reproduced with the same choice."""
    critic_inputs: str | None = None
    """Image mode: what the critics see besides the action: 'image+state' (the paper's asymmetric critic),
    'image' or 'state' (the critic-input ablation of the paper's Fig. 4). State mode: always the state."""
    gamma: float | None = None
    """Discount factor (paper 0.9; public code 0.99)."""
    tau: float | None = None
    """Polyak rate of the target critics, applied after every gradient step."""
    actor_lr: float | None = None
    """Adam learning rate of the actor."""
    critic_lr: float | None = None
    """Adam learning rate of the critics."""
    actor_weight_decay: float | None = None
    """Coupled L2 weight decay of the actor (PyTorch Adam weight_decay); critics have none."""
    batch_size: int | None = None
    """Transitions per gradient step."""
    awac_beta: float | None = None
    """AWAC temperature: weights = batch_size * softmax(advantage / beta) over the batch."""
    entropy_weight: float | None = None
    """w_E in L_pi = (1 - w_E) L_A + w_E L_E (preset: dmfd 0.1, awac 0, sac 1)."""
    entropy_alpha: float | None = None
    """alpha in L_E (fixed) or the initial value when learned (preset: dmfd/awac 0.5, sac 0.1)."""
    learn_alpha: bool | None = None
    """Learn alpha with the SAC temperature loss towards target_entropy (preset: sac only)."""
    alpha_lr: float | None = None
    """Adam learning rate of log alpha (when learned)."""
    target_entropy: float | None = None
    """Target entropy of the learned alpha; None = -action_dim."""
    backup_entropy: bool | None = None
    """Subtract alpha * log pi(a'|s') in the critic target (preset: sac only; DMfD uses alpha = 0 there)."""
    bootstrap_at_horizon: bool | None = None
    """Bootstrap through the horizon (infinite-horizon SAC baselines); DMfD treats it as terminal (b = r)."""
    log_std_min: float | None = None
    """log sigma = log_std_min + (log_std_max - log_std_min) * sigmoid(theta), theta init 0."""
    log_std_max: float | None = None
    """Upper bound of log sigma (see log_std_min)."""
    compute_dtype: str | None = None
    """Matmul/conv dtype: float32, or bfloat16 for mixed precision on a GPU (params stay float32)."""
    actor_ema: float | None = None
    """Polyak rate of an averaged copy of the actor, updated after every gradient step, that evaluations, GIFs and
    saved policies use instead of the last iterate (0: off, the paper's; the behaviour policy is always the
    trained actor). Averaging the last ~1/actor_ema iterates smooths the SGD noise of a short, demo-driven run."""
    obs_norm: bool | None = None
    """Standardise the reduced state (actor and critics) by the demo rows' mean and std, fixed at init (the
    paper feeds raw coordinates; the 'cpu' budget turns this on: a centimetre is then a visible input change)."""
    # --- baselines (reference_setup.md §9) ---
    objective: str | None = None
    """'rl' (actor-critic, all presets but bc) or 'bc' (behaviour cloning: actor only, demo rows only)."""
    bc_loss: str | None = None
    """BC loss: 'mse' (mean action vs demo action, the reference) or 'nll' (Gaussian NLL, fits sigma too)."""
    bc_lr: float | None = None
    """Adam learning rate of BC (bc, and the pre-training of sac_bc); reference run_bc.py."""
    bc_adam_b1: float | None = None
    """Adam beta1 of BC (reference: betas (0.95, 0.9))."""
    bc_adam_b2: float | None = None
    """Adam beta2 of BC."""
    bc_batch_size: int | None = None
    """Batch of the BC pre-training of sac_bc (bc itself samples batch_size, 512 by its preset)."""
    bc_pretrain_steps: int | None = None
    """sac_bc: BC gradient steps on the demos at init, before RL starts (0 = none)."""
    target_augs: int | None = None
    """DrQ K: random-shift views of s' averaged in the critic target (0 = use the batch as sampled)."""
    q_augs: int | None = None
    """DrQ M: random-shift views of s averaged in the critic loss; the first view feeds the actor (0 = as sampled)."""
    aug_pad: int | None = None
    """Pad of the in-update random shift (per sample) of sac_drq / sac_curl; the buffer's crop is then off."""
    actor_encoder: str | None = None
    """Image actor's encoder: 'own' (DMfD: trained by the actor loss; CURL adds its InfoNCE term) or
    'critic' (DrQ / SAC-AE: the first critic's encoder, trained by the critic loss only, detached in the
    actor loss; the pixels then learn from the Bellman error, the stronger signal)."""
    actor_update_every: int | None = None
    """Update the actor, the temperature, CURL's parts and the target critics on every k-th gradient step
    only (the critics every step): the SAC/CURL/DrQ references use 2, DMfD/AWAC 1."""
    curl_weight: float | None = None
    """Weight of CURL's InfoNCE loss added to the actor loss (0 = off; sac_curl 1); needs encoder 'code'."""
    encoder_tau: float | None = None
    """Polyak rate of CURL's momentum key encoder."""

# The paper's values of every field no preset or budget set (what an unset field ends as).
AGENT_DEFAULTS: dict = dict(
    hidden_dim=1024,
    activation="tanh",
    encoder="paper",
    feature_dim=50,
    encoder_channels=32,
    conv="xla",
    critic_inputs="image+state",
    gamma=0.9,
    tau=0.005,
    actor_lr=3e-4,
    critic_lr=3e-4,
    actor_weight_decay=1e-4,
    batch_size=256,
    awac_beta=2.0,
    alpha_lr=1e-4,
    log_std_min=-6.0,
    log_std_max=0.0,
    compute_dtype="float32",
    actor_ema=0.0,
    obs_norm=False,
    objective="rl",
    bc_loss="mse",
    bc_lr=5e-4,
    bc_adam_b1=0.95,
    bc_adam_b2=0.9,
    bc_batch_size=512,
    bc_pretrain_steps=0,
    target_augs=0,
    q_augs=0,
    aug_pad=2,
    actor_encoder="own",
    actor_update_every=1,
    curl_weight=0.0,
    encoder_tau=0.05,
)


@dataclasses.dataclass(frozen=True)
class Preset:
    agent: dict
    use_demos: bool
    rsi: bool  # RSI on: rsi_prob 0.2 (state) / 0.3 (image)
    demo_only: bool = False  # sample gradient batches from the (protected) demo rows only (bc)
    image_only: bool = False  # the method is defined on images (sac_drq, sac_curl)
    # trainer-level values (TrainConfig fields left None): buffer_capacity, random_steps
    train: dict = dataclasses.field(default_factory=dict)
    # agent values for some environments, by name prefix (the references tuned lr per task)
    per_env: dict = dataclasses.field(default_factory=dict)


# The SAC baselines' own settings (reference_setup.md §9, the CURL/SoftAgent SAC the paper ran):
# learned alpha from 0.1, batch 128, gamma 0.99, critic tau 0.01, actor and targets every 2 steps,
# lr 1e-3 (5e-4 on the cloth tasks), a 100k buffer and 1,000 uniformly random first env steps.
_SAC = dict(entropy_weight=1.0, entropy_alpha=0.1, learn_alpha=True, backup_entropy=True, bootstrap_at_horizon=True,
            batch_size=128, gamma=0.99, tau=0.01, actor_lr=1e-3, critic_lr=1e-3, actor_update_every=2)
_SAC_TRAIN = dict(buffer_capacity=100_000, random_steps=1000)
_SAC_PER_ENV = {"cloth": dict(actor_lr=5e-4, critic_lr=5e-4)}

PRESETS: dict[str, Preset] = {
    "dmfd": Preset(dict(entropy_weight=0.1, entropy_alpha=0.5, learn_alpha=False, backup_entropy=False,
                        bootstrap_at_horizon=False), use_demos=True, rsi=True),
    "awac": Preset(dict(entropy_weight=0.0, entropy_alpha=0.5, learn_alpha=False, backup_entropy=False,
                        bootstrap_at_horizon=False), use_demos=True, rsi=False),
    "sac": Preset(_SAC, use_demos=False, rsi=False, train=_SAC_TRAIN, per_env=_SAC_PER_ENV),
    "sac_lfd": Preset(_SAC, use_demos=True, rsi=False, train=_SAC_TRAIN, per_env=_SAC_PER_ENV),
}

# The remaining baselines (§9). Kept apart from PRESETS (the paper's four RL configurations).
BASELINES: dict[str, Preset] = {
    # the RL knobs are unused by BC; filled so the config resolves like any other
    "bc": Preset(dict(_SAC, objective="bc", hidden_dim=512, batch_size=512, encoder="bc"), use_demos=True, rsi=False,
                 demo_only=True),
    "sac_bc": Preset(dict(_SAC, bc_pretrain_steps=2000), use_demos=True, rsi=False, train=_SAC_TRAIN,
                     per_env=_SAC_PER_ENV),
    # DrQ's config.yml: batch 128, lr 1e-3, critic tau 0.01; its DrQ-style encoder is 'code'
    # DrQ: its actor reads the critic's detached encoder
    "sac_drq": Preset(dict(_SAC, target_augs=2, q_augs=2, encoder="code", actor_encoder="critic"), use_demos=False,
                      rsi=False, image_only=True, train=_SAC_TRAIN),
    # CURL: RAD-style single random-shift view for the RL losses + the contrastive term
    # CURL's image lr 3e-4 (1e-4 on Cloth Fold)
    "sac_curl": Preset(dict(_SAC, target_augs=1, q_augs=1, curl_weight=1.0, encoder="code", actor_lr=3e-4,
                            critic_lr=3e-4), use_demos=False, rsi=False, image_only=True, train=_SAC_TRAIN,
                       per_env={"cloth": dict(actor_lr=1e-4, critic_lr=1e-4)}),
}

ALGOS: dict[str, Preset] = {**PRESETS, **BASELINES}


def resolve_agent_config(config: AgentConfig, algo: str, env: str = "", budget: dict | None = None) -> AgentConfig:
    """Fill every field left ``None``, in order: the ``algo`` preset with its per-environment values for
    ``env``, then ``budget`` (a budget's agent values, :func:`dmfd_jax.training.config.budget_values`), then
    ``AGENT_DEFAULTS``. Fields set by the user are kept, whatever their value."""
    if algo not in ALGOS:
        raise ValueError(f"unknown ALGO {algo!r}; valid: {', '.join(ALGOS)}")
    preset = ALGOS[algo]
    values = dict(preset.agent)
    for prefix, extra in preset.per_env.items():
        if env.startswith(prefix):
            values.update(extra)
    values = {**AGENT_DEFAULTS, **(budget or {}), **values}
    fill = {k: v for k, v in values.items() if getattr(config, k) is None}
    return dataclasses.replace(config, **fill)


def check_agent_config(c: AgentConfig) -> None:
    """Raise ValueError (one line) on a bad setting."""
    unresolved = [f.name for f in dataclasses.fields(c) if getattr(c, f.name) is None and f.name != "target_entropy"]
    if unresolved:
        raise ValueError(f"agent config not resolved (call resolve_agent_config): {unresolved}")
    if c.activation not in ACTIVATIONS:
        raise ValueError(f"unknown activation {c.activation!r}; valid: {', '.join(ACTIVATIONS)}")
    if c.encoder not in ENCODERS:
        raise ValueError(f"unknown encoder {c.encoder!r}; valid: {', '.join(ENCODERS)}")
    if c.conv not in CONVS:
        raise ValueError(f"unknown conv {c.conv!r}; valid: {', '.join(CONVS)}")
    if c.critic_inputs not in CRITIC_INPUTS:
        raise ValueError(f"unknown critic_inputs {c.critic_inputs!r}; valid: {', '.join(CRITIC_INPUTS)}")
    if c.compute_dtype not in ("float32", "bfloat16"):
        raise ValueError(f"compute_dtype must be float32 or bfloat16, got {c.compute_dtype!r}")
    if not 0.0 <= c.entropy_weight <= 1.0:
        raise ValueError(f"entropy_weight must be in [0, 1], got {c.entropy_weight}")
    if not 0.0 < c.gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {c.gamma}")
    if not 0.0 < c.tau <= 1.0:
        raise ValueError(f"tau must be in (0, 1], got {c.tau}")
    if not 0.0 <= c.actor_ema <= 1.0:
        raise ValueError(f"actor_ema must be in [0, 1] (0: off), got {c.actor_ema}")
    for name in ("hidden_dim", "batch_size", "feature_dim", "encoder_channels", "actor_update_every"):
        if getattr(c, name) <= 0:
            raise ValueError(f"{name} must be > 0, got {getattr(c, name)}")
    if c.awac_beta <= 0:
        raise ValueError(f"awac_beta must be > 0, got {c.awac_beta}")
    if c.objective not in ("rl", "bc"):
        raise ValueError(f"objective must be 'rl' or 'bc', got {c.objective!r}")
    if c.bc_loss not in ("mse", "nll"):
        raise ValueError(f"bc_loss must be 'mse' or 'nll', got {c.bc_loss!r}")
    for name in ("bc_pretrain_steps", "target_augs", "q_augs", "aug_pad"):
        if getattr(c, name) < 0:
            raise ValueError(f"{name} must be >= 0, got {getattr(c, name)}")
    if c.actor_encoder not in ("own", "critic"):
        raise ValueError(f"actor_encoder must be 'own' or 'critic', got {c.actor_encoder!r}")
    if c.actor_encoder == "critic" and (c.critic_inputs == "state" or c.curl_weight > 0):
        raise ValueError("actor_encoder 'critic' needs an image critic (critic_inputs with image) and no CURL")
    if c.curl_weight < 0:
        raise ValueError(f"curl_weight must be >= 0, got {c.curl_weight}")
    if c.curl_weight > 0 and c.encoder != "code":
        raise ValueError("CURL (curl_weight > 0) needs encoder 'code' (its bilinear W is feature_dim^2)")


def agent_augments(c: AgentConfig) -> bool:
    """The update draws its own random-shift views (DrQ / CURL), so the buffer must not crop."""
    return c.target_augs > 0 or c.q_augs > 0 or c.curl_weight > 0
