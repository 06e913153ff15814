"""DMfD agent and baselines: networks (flax), pure losses, the update, and a probe env for tests."""

from .dmfd import ALGOS, BASELINES, PRESETS, Agent, AgentConfig, AgentState, make_agent, resolve_agent_config

__all__ = ["ALGOS", "BASELINES", "PRESETS", "Agent", "AgentConfig", "AgentState", "make_agent", "resolve_agent_config"]
