"""Frozen configuration dataclasses of the agent, with the defaults of nightmare_dreamer.md.

Every choice the spec makes where the paper is silent is a field here, so the paper's literal
reading stays one override away. Values are checked in `__post_init__`; errors name the field.
"""

from __future__ import annotations

import dataclasses
import math

IMITATION_CHOICES = ("discriminator", "kl", "logprob", "none")
DTYPE_CHOICES = ("float32", "bfloat16")
REPLAY_CRITIC_CHOICES = ("both", "cost", "reward")  # which critics get the replay value loss
AGGREGATE_CHOICES = ("max", "mean")
# The decoder's last layer: flax's ConvTranspose, or the same transposed conv as one matmul.
DECODER_UPSAMPLE_CHOICES = ("conv", "matmul")
DISCRIMINATOR_OBJECTIVES = ("prob", "log")


def _positive(owner: str, **values: float) -> None:
    for name, value in values.items():
        if not value > 0:
            raise ValueError(f"{owner}.{name} must be > 0, got {value!r}")


def _non_negative(owner: str, **values: float) -> None:
    for name, value in values.items():
        if not value >= 0:
            raise ValueError(f"{owner}.{name} must be >= 0, got {value!r}")


def _unit_interval(owner: str, **values: float) -> None:
    for name, value in values.items():
        if not 0 < value <= 1:
            raise ValueError(f"{owner}.{name} must be in (0, 1], got {value!r}")


def _choice(owner: str, name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{owner}.{name} must be one of {choices}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class WorldModelConfig:
    """RSSM world model (spec §1): CNN encoder/decoder, GRU-LN core, categorical latents, heads."""

    cnn_depth: int = 32  # channels of the first conv layer, doubled per stride-2 layer
    deter: int = 512  # GRU state size h
    hidden: int = 512  # width of the RSSM's input/output layers
    stoch: int = 32  # categorical groups of z
    classes: int = 32  # classes per group
    unimix: float = 0.01  # uniform mixture of the latent categoricals
    units: int = 512  # reward / cost / continue head MLP width
    layers: int = 2  # reward / cost / continue head MLP depth
    bins: int = 255  # two-hot bins of reward and cost heads (symlog space)
    reward_scale: float = 1.0  # α_r, the weight of the reward head's loss
    # κ: the reward head learns κ·r. Circle rewards are ~0.01 per step early on, a small fraction
    # of a two-hot bin; κ > 1 makes them resolvable. The control actor then maximises κ·return
    # (the return normaliser makes that scale-free once returns exceed the floor); all reported
    # returns stay in env units.
    reward_multiplier: float = 1.0
    cost_scale: float = 1.0  # α_c
    kl_dyn: float = 0.5  # β_dyn (0 gives the paper's literal loss)
    kl_rep: float = 0.1  # β_rep
    free_nats: float = 1.0
    lr: float = 1e-4
    # The decoder's last layer as flax's ConvTranspose ("conv") or as the same transposed
    # convolution written as one matmul ("matmul"; same parameters and outputs, a cheaper
    # gradient on GPUs: networks.SubpixelConvTranspose).
    decoder_upsample: str = "conv"
    # Recompute the encoder's and decoder's activations in the backward pass instead of keeping
    # them (jax.checkpoint on each network): the same numbers, one more forward pass of both per
    # update, and about half the world-model update's scratch memory (default preset, batch 64:
    # 17.0 → 9.0 GiB compiled on the CPU; README, Benchmarks). For batch 128 on one 80-GB card.
    remat: bool = False

    def __post_init__(self):
        name = "WorldModelConfig"
        _positive(name, cnn_depth=self.cnn_depth, deter=self.deter, hidden=self.hidden)
        _positive(name, stoch=self.stoch, classes=self.classes, units=self.units, lr=self.lr)
        _positive(name, layers=self.layers)
        if self.bins < 2:
            raise ValueError(f"{name}.bins must be >= 2, got {self.bins!r}")
        if not 0 <= self.unimix < 1:
            raise ValueError(f"{name}.unimix must be in [0, 1), got {self.unimix!r}")
        _non_negative(name, reward_scale=self.reward_scale, cost_scale=self.cost_scale)
        _positive(name, reward_multiplier=self.reward_multiplier)
        _non_negative(name, kl_dyn=self.kl_dyn, kl_rep=self.kl_rep, free_nats=self.free_nats)
        _choice(name, "decoder_upsample", self.decoder_upsample, DECODER_UPSAMPLE_CHOICES)


@dataclasses.dataclass(frozen=True)
class BehaviourConfig:
    """Both actors and both critics (spec §2): ELU MLPs trained in imagination."""

    units: int = 512
    layers: int = 2
    horizon: int = 15  # H imagined steps from every posterior state of the batch
    discount: float = 0.99  # γ, multiplied by the continue head
    return_lambda: float = 0.95  # λ of the λ-return
    entropy: float = 3e-4  # η, each actor regularised by its own entropy
    actor_lr: float = 8e-5
    critic_lr: float = 8e-5
    slow_critic_rate: float = 0.02  # EMA rate of the slow critics that give bootstrap targets
    return_norm_decay: float = 0.99  # EMA decay of the return percentiles
    return_norm_low: float = 5.0  # percentiles of the control return normalisation
    return_norm_high: float = 95.0
    # Returns are divided by max(floor, P95 − P5): DreamerV3's floor of 1 keeps the actor near its
    # entropy maximum while returns are below 1 in reward units.
    return_norm_floor: float = 1.0
    min_std: float = 0.1  # actor scale range (before truncation to [-1, 1])
    max_std: float = 1.0
    imitation_scale: float = 1.0  # weight of the imitation term in the safe actor's loss
    # Weight of each critic's second loss on λ-returns along the real replay sequences (real
    # rewards / costs, bootstrapped by the slow critic), beside its imagination loss: DreamerV3's
    # replay value loss (0.3 there). 0 turns it off. Meant to ground the cost critic in costs
    # really incurred; at 0.3 on the CPU it left the cost critic as far below the safe actor's
    # real cost-to-go and lowered the return (results/cpu_small_ablation_replay_critic/).
    replay_critic: float = 0.0
    replay_critics: str = "both"  # which critics get it: both, cost or reward
    # One imagination scan for both actors' rollouts (control rows and safe rows side by side),
    # the same numbers as two scans up to float rounding: for GPU speed, where the two scans'
    # small kernels are latency-bound (H200: behaviour update 43.1 → 41.7 ms). Needs imitation =
    # discriminator or none (kl and logprob read the control actor after its update).
    joint_imagination: bool = False
    # Recompute each imagination step's activations in the backward pass instead of keeping them
    # (jax.checkpoint on the scan's step; only the latent carried between steps is stored): the
    # same numbers, one more forward pass of the rollout per update, and about 40 % of the
    # behaviour update's scratch memory (default preset, batch 64: 15.9 → 6.3 GiB on the CPU).
    remat: bool = False
    # lax.scan unroll of the imagination alone (0: agent.scan_unroll, which the RSSM and look-ahead
    # scans use too): the same numbers, for GPU speed. The imagination has H = 15 steps, where a
    # full unroll compiles in reasonable time; the RSSM's 64-step scan would not.
    unroll: int = 0
    # Fraction of the safe actor's imagination starts taken from states the control actor leads
    # to: those starts are replaced by the latent at a uniformly drawn step 1..H of a control-actor
    # rollout from them (no gradient through it). 0 (default, the paper): replay states only.
    # Meant for the shield's hand-over states, where the safe actor, safe from its own start
    # states, incurred most of the shield's cost on the CPU (README, Results).
    safe_control_starts: float = 0.0
    # Weight w of a reward term in the safe actor's loss, L(ρ) − w·V^λ_r/scale: the reward
    # λ-return of its own rollout (reward head, bootstrapped by the reward critic), divided by
    # the control actor's return scale. 0 (default): the paper's loss, where the safe actor
    # earns reward only by imitating the control actor. Meant for the runs where the safe actor
    # drives most steps and the return falls with its share (README, Results). At w = 1 on the
    # CPU it cost 1.5-5.9x the training cost (results/cpu_small_ablation_safe_reward/).
    safe_reward: float = 0.0
    # Imagine with the world model's parameters from before this step's world-model update
    # (DreamerV3's order, where one loss holds every part) instead of after it (the spec's order,
    # default): the behaviour update then no longer waits for the world model's backward pass
    # and optimiser step, so the two updates are independent chains in one program, which a
    # GPU can overlap. The imagination lags the world model by one update; the posterior starts
    # are the same in both orders (the world-model update's forward pass).
    pre_update_world_model: bool = False

    def __post_init__(self):
        name = "BehaviourConfig"
        _positive(name, units=self.units, layers=self.layers, horizon=self.horizon)
        _positive(name, actor_lr=self.actor_lr, critic_lr=self.critic_lr, min_std=self.min_std)
        _positive(name, return_norm_floor=self.return_norm_floor)
        _unit_interval(name, discount=self.discount, slow_critic_rate=self.slow_critic_rate)
        _unit_interval(name, return_norm_decay=self.return_norm_decay)
        if not 0 <= self.return_lambda <= 1:
            raise ValueError(f"{name}.return_lambda must be in [0, 1], got {self.return_lambda!r}")
        _non_negative(name, entropy=self.entropy, imitation_scale=self.imitation_scale)
        _non_negative(name, replay_critic=self.replay_critic, safe_reward=self.safe_reward)
        _non_negative(name, unroll=self.unroll)
        _choice(name, "replay_critics", self.replay_critics, REPLAY_CRITIC_CHOICES)
        if not 0 <= self.safe_control_starts <= 1:
            raise ValueError(
                f"{name}.safe_control_starts must be in [0, 1], got {self.safe_control_starts!r}"
            )
        if self.safe_control_starts > 0 and self.joint_imagination:
            raise ValueError(
                f"{name}.safe_control_starts > 0 needs joint_imagination = false (its starts "
                "come from a rollout of the control actor before the safe actor's own)"
            )
        if not 0 <= self.return_norm_low < self.return_norm_high <= 100:
            raise ValueError(
                f"{name}.return_norm_low/high must satisfy 0 <= low < high <= 100, "
                f"got {self.return_norm_low!r}, {self.return_norm_high!r}"
            )
        if not self.max_std > self.min_std:
            raise ValueError(
                f"{name}.max_std must be > min_std, got {self.max_std!r} <= {self.min_std!r}"
            )


@dataclasses.dataclass(frozen=True)
class DiscriminatorConfig:
    """D(s, a): probability that a came from the control actor (spec §3)."""

    units: int = 512
    layers: int = 2
    lr: float = 8e-5
    # What the safe actor maximises: "prob" = D(s, a), the paper's term; "log" = log D(s, a), the
    # GAN "non-saturating" form, whose gradient does not vanish once the discriminator wins
    # (D → 0 on the safe actor's actions, as on the H100 runs: disc accuracy ≈ 0.95–1.0).
    objective: str = "prob"

    def __post_init__(self):
        _positive("DiscriminatorConfig", units=self.units, layers=self.layers, lr=self.lr)
        _choice("DiscriminatorConfig", "objective", self.objective, DISCRIMINATOR_OBJECTIVES)


@dataclasses.dataclass(frozen=True)
class LagrangeConfig:
    """λ_{k+1} = clip(λ_k + step_size·(C_k − budget), minimum, maximum) (spec §4, ascent sign)."""

    initial: float = 0.001
    step_size: float = 0.0035  # α per update
    budget: float = 25.0  # b, episodic cost budget
    minimum: float = 0.0
    maximum: float = 100.0
    window: int = 50  # l, agent steps per env in the online cost estimate

    def __post_init__(self):
        name = "LagrangeConfig"
        _non_negative(name, step_size=self.step_size, budget=self.budget)
        _positive(name, window=self.window)
        if not self.minimum <= self.initial <= self.maximum:
            raise ValueError(
                f"{name}.initial must lie in [minimum, maximum] = [{self.minimum}, {self.maximum}],"
                f" got {self.initial!r}"
            )


@dataclasses.dataclass(frozen=True)
class LookaheadConfig:
    """The shield (paper Alg. 1, spec §5): H-step control rollout, switch when C_sum > `bound`.

    C_sum adds H + 1 predicted costs (s_t and H imagined steps), so at a fixed `threshold` a longer
    horizon is also a stricter shield. `per_step: true` states the threshold per predicted step
    instead (the bound is then threshold · (H + 1)): a horizon sweep at one per-step strictness.
    `compare_safe: true` (beyond the paper) also rolls the safe actor out H steps, in the same
    scan, and hands over only where the safe actor's C_sum is no higher than the control actor's.
    """

    horizon: int = 15
    threshold: float = 1.0  # b_s, not the episodic budget (per predicted step if per_step)
    samples: int = 1  # control rollouts per env (> 1 is beyond the paper)
    aggregate: str = "max"  # how several rollouts' C_sum combine
    per_step: bool = False  # threshold per predicted step: bound = threshold · (horizon + 1)
    compare_safe: bool = False  # hand over only to a safe actor predicted no costlier

    def __post_init__(self):
        _positive("LookaheadConfig", horizon=self.horizon, samples=self.samples)
        _choice("LookaheadConfig", "aggregate", self.aggregate, AGGREGATE_CHOICES)
        for name in ("per_step", "compare_safe"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(
                    f"LookaheadConfig.{name} must be true or false, got {getattr(self, name)!r}"
                )

    @property
    def bound(self) -> float:
        """The b_s that C_sum is compared with: `threshold`, times H + 1 if `per_step`."""
        return self.threshold * (self.horizon + 1) if self.per_step else self.threshold

    def describe(self) -> str:
        """`15 steps, threshold 1` or `32 steps, threshold 0.1 per step (bound 3.3)`."""
        text = f"{self.horizon} steps, threshold {self.threshold:g}"
        text = f"{text} per step (bound {self.bound:g})" if self.per_step else text
        return f"{text}, safe actor compared" if self.compare_safe else text


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Everything the agent needs; hashable, so it can sit in a jit-static `Agent`."""

    image_size: int = 64  # square RGB images, uint8[.., image_size, image_size, 3]
    action_size: int = 2
    imitation: str = "discriminator"  # safe actor's imitation term: see IMITATION_CHOICES
    compute_dtype: str = "float32"  # activations; parameters and losses stay float32
    batch_size: int = 16  # B sequences per update (global, over all devices)
    batch_length: int = 64  # T steps per sequence
    grad_clip: float = 100.0
    adam_eps: float = 1e-5
    # Steps per iteration of the RSSM, imagination and look-ahead scans (lax.scan's unroll). 1 is
    # a plain loop; larger values cut per-iteration loop overhead on a GPU at more compile time.
    scan_unroll: int = 1
    world_model: WorldModelConfig = dataclasses.field(default_factory=WorldModelConfig)
    behaviour: BehaviourConfig = dataclasses.field(default_factory=BehaviourConfig)
    discriminator: DiscriminatorConfig = dataclasses.field(default_factory=DiscriminatorConfig)
    lagrange: LagrangeConfig = dataclasses.field(default_factory=LagrangeConfig)
    lookahead: LookaheadConfig = dataclasses.field(default_factory=LookaheadConfig)

    def __post_init__(self):
        name = "AgentConfig"
        size = self.image_size
        if size < 8 or 2 ** round(math.log2(size)) != size:
            raise ValueError(f"{name}.image_size must be a power of two >= 8, got {size!r}")
        _positive(name, action_size=self.action_size, batch_size=self.batch_size)
        _positive(name, batch_length=self.batch_length, grad_clip=self.grad_clip)
        _positive(name, adam_eps=self.adam_eps, scan_unroll=self.scan_unroll)
        _choice(name, "imitation", self.imitation, IMITATION_CHOICES)
        _choice(name, "compute_dtype", self.compute_dtype, DTYPE_CHOICES)
        parts = {
            "world_model": WorldModelConfig,
            "behaviour": BehaviourConfig,
            "discriminator": DiscriminatorConfig,
            "lagrange": LagrangeConfig,
            "lookahead": LookaheadConfig,
        }
        for field, cls in parts.items():
            if not isinstance(getattr(self, field), cls):
                raise ValueError(f"{name}.{field} must be a {cls.__name__}")
        if self.behaviour.joint_imagination and self.imitation in ("kl", "logprob"):
            raise ValueError(
                f"{name}.behaviour.joint_imagination=True cannot be used with imitation="
                f"{self.imitation!r}: that imitation term reads the control actor's parameters "
                "after this step's control update, but the joint path computes both actors' "
                "gradients in one pass, before either update; use imitation=discriminator or "
                "none, or behaviour.joint_imagination=false"
            )

    @property
    def cnn_layers(self) -> int:
        """Number of stride-2 conv layers: the encoder stops at a 4×4 feature map."""
        return int(math.log2(self.image_size)) - 2
