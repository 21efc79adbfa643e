"""The agent's state pytrees: arrays only, so they jit, pmap and checkpoint as they are."""

from __future__ import annotations

from typing import Any

import jax
from flax import struct

from nightmare_jax.behaviour import ReturnNormState
from nightmare_jax.lagrange import LagrangeState
from nightmare_jax.world_model import Latent


@struct.dataclass
class TrainState:
    """Parameters and optimiser state of one trained part."""

    params: Any
    opt_state: Any


@struct.dataclass
class CriticState:
    """A critic: parameters, optimiser state and the slow EMA copy that gives bootstrap targets."""

    params: Any
    opt_state: Any
    slow_params: Any


@struct.dataclass
class AgentState:
    """Everything that changes during training (arrays only; checkpoints as is)."""

    world_model: TrainState
    control_actor: TrainState
    safe_actor: TrainState
    reward_critic: CriticState
    cost_critic: CriticState
    discriminator: TrainState
    lagrange: LagrangeState
    return_norm: ReturnNormState
    step: jax.Array  # int32[], updates done


@struct.dataclass
class PolicyCarry:
    """Per-env policy memory between `act` calls: posterior latent [N] and prev_action f32[N, A]."""

    latent: Latent
    prev_action: jax.Array
