"""DMfD agent and baselines: configuration and presets, networks (flax), pure losses, the update."""

from .dmfd import ALGOS, BASELINES, PRESETS, Agent, AgentConfig, AgentState, make_agent, resolve_agent_config

__all__ = ["ALGOS", "BASELINES", "PRESETS", "Agent", "AgentConfig", "AgentState", "make_agent", "resolve_agent_config"]
