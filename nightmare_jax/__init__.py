"""Nightmare Dreamer in JAX: a world-model agent with a control actor, a safe actor and a shield."""

from nightmare_jax.agent import Agent
from nightmare_jax.config import (
    AgentConfig,
    BehaviourConfig,
    DiscriminatorConfig,
    LagrangeConfig,
    LookaheadConfig,
    WorldModelConfig,
)
from nightmare_jax.lagrange import CostTracker, LagrangeState
from nightmare_jax.state import AgentState, CriticState, PolicyCarry, TrainState
from nightmare_jax.world_model import Latent

ActorCriticConfig = BehaviourConfig  # the name the brief uses; one class

__all__ = [
    "ActorCriticConfig",
    "Agent",
    "AgentConfig",
    "AgentState",
    "BehaviourConfig",
    "CostTracker",
    "CriticState",
    "DiscriminatorConfig",
    "LagrangeConfig",
    "LagrangeState",
    "Latent",
    "LookaheadConfig",
    "PolicyCarry",
    "TrainState",
    "WorldModelConfig",
]
