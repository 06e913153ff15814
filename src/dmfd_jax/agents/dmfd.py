"""The DMfD agent and its baselines as configurations of the same parts: :func:`make_agent` and the
presets' public names.

``make_agent(config, action_dim, use_image)`` returns ``Agent(init, act, update)``, pure functions:

    agent_state = agent.init(key, obs_example)                   # obs_example: Observation [B, ...]
    action = agent.act(agent_state.actor_params, obs, key)        # sample; key=None -> mean
    agent_state, metrics = agent.update(agent_state, batch, key)  # one gradient step

Every preset but BC is the actor-critic of :mod:`.actor_critic` (critic step, then actor, temperature
and targets; tau = 0.005 unless a preset sets it); BC is :mod:`.bc`, standalone.

Presets (``PRESETS``): the differences between the algorithms are only these knobs:

| preset  | w_E | alpha            | entropy in backup | bootstrap at horizon | demos | RSI         |
|---------|-----|------------------|-------------------|----------------------|-------|-------------|
| dmfd    | 0.1 | 0.5 fixed        | no                | no (terminal)        | yes   | 0.2 / 0.3   |
| awac    | 0   | (unused)         | no                | no                   | yes   | 0           |
| sac     | 1   | learned, init 0.1| yes               | yes                  | no    | 0           |
| sac_lfd | 1   | learned, init 0.1| yes               | yes                  | yes   | 0           |

The SAC presets also carry the SAC reference's own settings (§9): batch 128, gamma 0.99, critic tau
0.01, actor / temperature / targets updated every 2nd step, lr 1e-3 (5e-4 on the cloth tasks), a 100k
buffer (so a large demo set is truncated to its last 100k rows, as in the reference) and 1,000 uniformly
random first env steps. DMfD and AWAC keep the paper's (gamma 0.9, batch 256, lr 3e-4, every step).

Baselines (``BASELINES``, reference_setup.md §9; ``ALGOS`` = both tables) add these knobs:

| preset   | on top of     | what changes                                                                   |
|----------|---------------|--------------------------------------------------------------------------------|
| bc       | -             | ``objective='bc'``: actor only, MSE to demo actions, demo rows only, 512 wide;  |
|          |               | images through the reference's BC CNN (encoder 'bc': 64/128/256, 4x4, stride 2) |
| sac_bc   | sac_lfd       | actor first trained by BC for ``bc_pretrain_steps`` on the demos (same run)     |
| sac_drq  | sac (image)   | K = M = 2 shift views averaged in target / critic loss (DrQ's config.yml = SAC's values) |
|          |               | and the actor reads the first critic's encoder, detached                       |
| sac_curl | sac (image)   | one random-shift view (RAD) + CURL InfoNCE on the actor's encoder (momentum key |
|          |               | encoder); lr 3e-4 (1e-4 on the cloth tasks)                                    |

The DrQ / CURL / shared-encoder pieces are :mod:`.extensions`, composed into the update at construction.

Preset values fill the fields left ``None`` (:mod:`.config`): a value set explicitly always wins.
"""

from __future__ import annotations

from .actor_critic import make_actor_critic
from .bc import make_bc_agent
from .config import (  # noqa: F401  (re-exported: the agent's public names)
    ALGOS,
    BASELINES,
    PRESETS,
    AgentConfig,
    Preset,
    agent_augments,
    check_agent_config,
    resolve_agent_config,
)
from .core import Agent, AgentState, policy_params  # noqa: F401  (re-exported)


def make_agent(config: AgentConfig, action_dim: int, use_image: bool) -> Agent:
    """The agent of a resolved ``config`` (:func:`resolve_agent_config`); ValueError on a bad setting."""
    check_agent_config(config)
    if config.objective == "bc":
        return make_bc_agent(config, action_dim, use_image)
    return make_actor_critic(config, action_dim, use_image)
