"""The Nightmare Dreamer agent: the pure `init`, `act` and `train_step` (state pytrees: state.py).

`Agent` is a frozen, hashable object (config, network definitions, optimisers, axis name) that jit
closes over; `AgentState` holds arrays only. `train_step` updates, in this order: world model →
control actor + reward critic → safe actor + cost critic → discriminator → Lagrange multiplier.

Randomness inside `train_step` is drawn per sequence from `fold_in(key, global sequence index)`, so
a pmapped step on a split batch (same key on every device) draws the same numbers as one device on
the whole batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from nightmare_jax import discriminator as disc_lib
from nightmare_jax import lagrange as lagrange_lib
from nightmare_jax import optim, parallel
from nightmare_jax import shield as shield_lib
from nightmare_jax.behaviour import Behaviour, Dynamics, ReturnNormState, replay_targets
from nightmare_jax.config import AgentConfig
from nightmare_jax.keys import as_key, keys_like, split_keys
from nightmare_jax.state import AgentState, CriticState, PolicyCarry, TrainState
from nightmare_jax.validation import check_act_inputs, check_batch
from nightmare_jax.world_model import Latent, WorldModel

ACT_MODES = ("shield", "control", "safe")


class Agent:
    """Frozen Nightmare Dreamer agent; hashable by (config, axis_name)."""

    def __init__(self, config: AgentConfig, axis_name: str | None = None):
        if not isinstance(config, AgentConfig):
            raise ValueError(f"config must be an AgentConfig, got {type(config).__name__}")
        dtype = config.compute_dtype
        parts = {
            "config": config,
            "axis_name": axis_name,
            "world_model": WorldModel(config),
            "behaviour": Behaviour(
                config.behaviour,
                config.action_size,
                config.world_model.bins,
                dtype,
                axis_name,
                config.behaviour.unroll or config.scan_unroll,
            ),
            "discriminator": disc_lib.Discriminator(config.discriminator, dtype),
        }
        for name, value in parts.items():
            object.__setattr__(self, name, value)

        def adam(lr: float) -> optax.GradientTransformation:
            return optim.adam(lr, config.adam_eps, config.grad_clip)

        b = config.behaviour
        optimisers = {
            "world_model": adam(config.world_model.lr),
            "actor": adam(b.actor_lr),
            "critic": adam(b.critic_lr),
            "discriminator": adam(config.discriminator.lr),
        }
        object.__setattr__(self, "optimisers", optimisers)

    def __setattr__(self, name, value):
        raise AttributeError("Agent is frozen")

    def __hash__(self) -> int:
        return hash((self.config, self.axis_name))

    def __eq__(self, other) -> bool:
        return (
            isinstance(other, Agent)
            and self.config == other.config
            and self.axis_name == other.axis_name
        )

    def __repr__(self) -> str:
        return f"Agent(axis_name={self.axis_name!r}, config={self.config!r})"

    # ------------------------------------------------------------------ state

    def init(self, key: jax.Array) -> AgentState:
        """Fresh AgentState: all parameters, optimiser states, λ_p = initial, step 0."""
        # Jitted: op-by-op flax init of every part is slow (a minute on a busy 2-core CPU).
        return jax.jit(self._init)(as_key(key))

    def _init(self, key: jax.Array) -> AgentState:
        names = ["world_model", "control", "safe", "reward", "cost", "disc"]
        keys = dict(zip(names, jax.random.split(as_key(key), len(names)), strict=True))
        feat = self.world_model.feature_size
        opt = self.optimisers

        def train_state(params, optimiser):
            return TrainState(params, optimiser.init(params))

        def critic_state(params):
            return CriticState(params, opt["critic"].init(params), params)

        return AgentState(
            world_model=train_state(self.world_model.init(keys["world_model"]), opt["world_model"]),
            control_actor=train_state(
                self.behaviour.init_actor(keys["control"], feat), opt["actor"]
            ),
            safe_actor=train_state(self.behaviour.init_actor(keys["safe"], feat), opt["actor"]),
            reward_critic=critic_state(self.behaviour.init_critic(keys["reward"], feat)),
            cost_critic=critic_state(self.behaviour.init_critic(keys["cost"], feat)),
            discriminator=train_state(
                self.discriminator.init(keys["disc"], feat, self.config.action_size),
                opt["discriminator"],
            ),
            lagrange=lagrange_lib.LagrangeState.create(self.config.lagrange),
            return_norm=ReturnNormState.create(),
            step=jnp.zeros((), jnp.int32),
        )

    def init_policy(self, num_envs: int) -> PolicyCarry:
        """Policy carry for N envs: zero latent and zero previous action."""
        return PolicyCarry(
            self.world_model.initial_latent((num_envs,)),
            jnp.zeros((num_envs, self.config.action_size), jnp.float32),
        )

    # ------------------------------------------------- single-step model pieces

    def img_step(
        self, wm_params: dict, latent: Latent, action: jax.Array, key: jax.Array | None = None
    ) -> Latent:
        """Prior step ŝ_{t+1} ~ p(·|s_t, a_t), latent[...], action f32[..., A]; key None: mode."""
        return self.world_model.img_step(
            wm_params, latent, action, None if key is None else as_key(key)
        )

    def obs_step(
        self,
        wm_params: dict,
        latent: Latent,
        prev_action: jax.Array,
        image: jax.Array,
        is_first: jax.Array,
        key: jax.Array | None = None,
    ) -> Latent:
        """Posterior s_t from s_{t-1}[N], a_{t-1} f32[N, A], image uint8[N, S, S, 3], is_first."""
        embed = self.world_model.encode(wm_params, image)
        key = None if key is None else as_key(key)  # one key for the batch: few, large kernels
        return self.world_model.obs_step(wm_params, latent, prev_action, embed, is_first, key)[0]

    def cost_mean(self, wm_params: dict, latent: Latent) -> jax.Array:
        """Cost head mean f32[...] at latents [...]."""
        return self.world_model.cost_mean(wm_params, latent)

    def control_action(
        self, actor_params: dict, latent: Latent, key: jax.Array | None = None
    ) -> jax.Array:
        """a ~ π_φ(·|s) f32[..., A] for latents [...]; key None gives the mode."""
        features = self.world_model.features(latent)
        return self.behaviour.sample_action(
            actor_params, features, None if key is None else as_key(key)
        )

    def safe_action(
        self, actor_params: dict, latent: Latent, key: jax.Array | None = None
    ) -> jax.Array:
        """a ~ π_ρ(·|s) f32[..., A] for latents [...]; key None gives the mode."""
        return self.control_action(actor_params, latent, key)  # same network family

    # ------------------------------------------------------------- the policy

    def lookahead(
        self, state: AgentState, latent: Latent, key: jax.Array, explore: bool = True
    ) -> shield_lib.LookaheadResult:
        """(cost_sum f32[N], predicted_costs f32[N, H+1], control_action f32[N, A]) at latent[N]."""
        actor_params = state.control_actor.params
        policy = lambda s, k: self.control_action(actor_params, s, k if explore else None)
        return shield_lib.lookahead(policy=policy, **self._lookahead_args(state, latent, key))

    def lookahead_pair(
        self, state: AgentState, latent: Latent, key: jax.Array, explore: bool = True
    ) -> tuple[shield_lib.LookaheadResult, shield_lib.LookaheadResult]:
        """The look-ahead under the control actor and under the safe actor, from one scan over
        2N rollouts (`lookahead.compare_safe`): (control's result, safe's), each [N]. The safe
        result's `control_action` is the safe actor's first action, which started its rollout."""
        control, safe = state.control_actor.params, state.safe_actor.params
        policies = (
            lambda s, k: self.control_action(control, s, k if explore else None),
            lambda s, k: self.safe_action(safe, s, k if explore else None),
        )
        return shield_lib.lookahead_pair(
            policies=policies, **self._lookahead_args(state, latent, key)
        )

    def _lookahead_args(self, state: AgentState, latent: Latent, key: jax.Array) -> dict:
        """shield.lookahead's arguments but the policy: the world model and the config's."""
        wm_params = state.world_model.params
        look = self.config.lookahead
        return dict(
            step=lambda s, a, k: self.img_step(wm_params, s, a, k),
            cost=lambda s: self.cost_mean(wm_params, s),
            latent=latent,
            key=as_key(key),
            horizon=look.horizon,
            samples=look.samples,
            aggregate=look.aggregate,
            unroll=self.config.scan_unroll,
        )

    def act(
        self,
        state: AgentState,
        carry: PolicyCarry,
        image: jax.Array,
        is_first: jax.Array,
        key: jax.Array,
        mode: str = "shield",
        explore: bool = True,
    ) -> tuple[jax.Array, PolicyCarry, dict]:
        """Actions f32[N, A] for images uint8[N, S, S, 3]; mode (static) ∈ shield|control|safe."""
        if mode not in ACT_MODES:
            raise ValueError(f"act: mode must be one of {ACT_MODES}, got {mode!r}")
        check_act_inputs(self.config, carry.prev_action.shape[0], image, is_first)
        obs_key, look_key, safe_key = jax.random.split(as_key(key), 3)
        latent = self.obs_step(
            state.world_model.params, carry.latent, carry.prev_action, image, is_first, obs_key
        )
        safe_cost_sum = None
        if self.config.lookahead.compare_safe:
            # The safe actor's rollout starts with the action it would execute.
            result, safe_result = self.lookahead_pair(state, latent, look_key, explore)
            safe, safe_cost_sum = safe_result.control_action, safe_result.cost_sum
        else:
            result = self.lookahead(state, latent, look_key, explore)
            safe = self.safe_action(state.safe_actor.params, latent, safe_key if explore else None)
        if mode == "shield":
            action, use_safe = shield_lib.switch(
                result.cost_sum,
                self.config.lookahead.bound,
                result.control_action,
                safe,
                safe_cost_sum,
            )
        elif mode == "control":
            action, use_safe = result.control_action, jnp.zeros(is_first.shape, bool)
        else:
            action, use_safe = safe, jnp.ones(is_first.shape, bool)
        info = {
            "shield/use_safe": use_safe,
            "shield/cost_sum": result.cost_sum,
            "shield/predicted_costs": result.predicted_costs,
            "shield/safe_action": safe,  # what the safe actor would do, whichever acted
            "shield/control_action": result.control_action,  # and the control actor
        }
        if safe_cost_sum is not None:
            info["shield/safe_cost_sum"] = safe_cost_sum  # C_sum under the safe actor
        return action, PolicyCarry(latent, action), info

    # ------------------------------------------------- world-model helpers

    def observe(
        self,
        state: AgentState,
        image: jax.Array,
        action: jax.Array,
        is_first: jax.Array,
        key: jax.Array | None = None,
    ) -> Latent:
        """Posterior latents [T, B] of image uint8[T, B, S, S, 3]; key None: posterior modes."""
        params = state.world_model.params
        embed = self.world_model.encode(params, image)
        keys = keys_like(key, is_first.shape)
        return self.world_model.observe(params, embed, action, is_first, keys).posterior

    def imagine_with_actions(
        self, state: AgentState, latent: Latent, action: jax.Array, key: jax.Array | None = None
    ) -> Latent:
        """Open-loop prior latents [T, B] from latent[B] under action f32[T, B, A]."""
        keys = keys_like(key, action.shape[:2])
        return self.world_model.imagine_with_actions(state.world_model.params, latent, action, keys)

    def decode(self, state: AgentState, latents: Latent) -> jax.Array:
        """Decoded image f32[..., S, S, 3] in [0, 1] for latents [...]."""
        return self.world_model.decode(state.world_model.params, latents)

    # --------------------------------------------------------------- training

    def _dynamics(self, wm_params: dict) -> Dynamics:
        wm = self.world_model
        return Dynamics(
            step=lambda s, a, k: wm.img_step(wm_params, s, a, k),
            features=wm.features,
            reward=lambda s: wm.reward_mean(wm_params, s),
            cost=lambda s: wm.cost_mean(wm_params, s),
            cont=lambda s: wm.cont_prob(wm_params, s),
        )

    def _mean(self, tree):
        """Average over devices when running under pmap."""
        if self.axis_name is None:
            return tree
        return jax.lax.pmean(tree, self.axis_name)

    def _apply(self, part: TrainState | CriticState, grads, optimiser):
        updates, opt_state = optimiser.update(grads, part.opt_state, part.params)
        return part.replace(params=optax.apply_updates(part.params, updates), opt_state=opt_state)

    def _sequence_keys(self, key: jax.Array, batch_size: int) -> jax.Array:
        """keys[B] = fold_in(key, global sequence index): independent of the device split."""
        offset = 0
        if self.axis_name is not None:
            offset = jax.lax.axis_index(self.axis_name) * batch_size
        index = offset + jnp.arange(batch_size)
        return jax.vmap(jax.random.fold_in, (None, 0))(as_key(key), index)

    def _starts(self, posterior: Latent, key: jax.Array) -> tuple[Latent, jax.Array]:
        """Flatten posterior [T, B] into M = T·B stop-gradiented starts, with one key per start."""
        T, B = posterior.deter.shape[:2]
        keys = split_keys(self._sequence_keys(key, B), T).reshape(T * B)
        starts = jax.tree.map(
            lambda x: jax.lax.stop_gradient(x.reshape((T * B,) + x.shape[2:])), posterior
        )
        return starts, keys

    def _imitation(self, state: AgentState, start_features: jax.Array, keys: jax.Array):
        kind = self.config.imitation
        behaviour = self.behaviour
        control = jax.lax.stop_gradient(state.control_actor.params)
        if kind == "discriminator":
            return disc_lib.discriminator_penalty(self.discriminator, state.discriminator.params)
        if kind == "kl":
            return disc_lib.kl_penalty(
                behaviour.actor_dist, lambda f: behaviour.actor_dist(control, f)
            )
        if kind == "logprob":
            action = behaviour.sample_action(control, start_features, keys)
            return disc_lib.logprob_penalty(behaviour.actor_dist, action)
        return disc_lib.no_penalty()

    def update_world_model(
        self, state: AgentState, batch: dict, key: jax.Array
    ) -> tuple[AgentState, Latent, dict]:
        """One world-model update on batch [T, B]; returns (state, posterior [T, B], metrics)."""
        check_batch(self.config, batch)
        T, B = batch["is_first"].shape
        keys = split_keys(self._sequence_keys(key, B), T)  # [T, B]
        grads, (metrics, posterior) = jax.grad(self.world_model.loss, has_aux=True)(
            state.world_model.params, batch, keys
        )
        grads = self._mean(grads)
        metrics["wm/grad_norm"] = optim.global_norm(grads)
        part = self._apply(state.world_model, grads, self.optimisers["world_model"])
        return state.replace(world_model=part), posterior, metrics

    def update_control(
        self, state: AgentState, posterior: Latent, key: jax.Array, batch: dict | None = None
    ) -> tuple[AgentState, dict]:
        """Control actor on its own rollouts from posterior [T, B], then the reward critic (also
        on the real rewards of `batch`, the posterior's own [T, B] batch, when
        `behaviour.replay_critic` > 0)."""
        starts, keys = self._starts(posterior, key)
        grads, (metrics, return_norm, targets, _) = jax.grad(
            self.behaviour.control_loss, has_aux=True
        )(
            state.control_actor.params,
            self._dynamics(state.world_model.params),
            state.reward_critic.slow_params,
            state.return_norm,
            starts,
            keys,
        )
        state = state.replace(return_norm=return_norm)
        return self._update_actor_critic(
            state, "control", grads, metrics, targets, posterior, batch
        )

    def _safe_inputs(self, state: AgentState, posterior: Latent, key: jax.Array):
        """The safe actor's starts [M], rollout keys [M] and imitation penalty."""
        starts, keys = self._starts(posterior, key)
        if self.config.behaviour.safe_control_starts > 0:
            keys, led_keys = split_keys(keys, 2)
            starts = self._control_led_starts(state, starts, led_keys)
        rollout_keys, imitation_keys = split_keys(keys, 2)
        imitation = self._imitation(state, self.world_model.features(starts), imitation_keys)
        return starts, rollout_keys, imitation

    def _control_led_starts(self, state: AgentState, starts: Latent, keys: jax.Array) -> Latent:
        """`starts` [M] with n = round(safe_control_starts · M) rows, spread evenly over them,
        replaced by where the control actor leads: the latent at a uniformly drawn step 1..H of a
        control-actor rollout from that row (stop-gradiented)."""
        m = keys.shape[0]
        n = int(round(self.config.behaviour.safe_control_starts * m))
        if n == 0:
            return starts
        rows = (jnp.arange(n) * m) // n
        rollout_keys, step_keys = split_keys(keys[rows], 2)
        head = jax.tree.map(lambda x: x[rows], starts)
        traj = self.behaviour.rollout(
            jax.lax.stop_gradient(state.control_actor.params),
            self._dynamics(jax.lax.stop_gradient(state.world_model.params)),
            head,
            rollout_keys,
        )
        horizon = traj.actions.shape[0]
        steps = jax.vmap(lambda k: jax.random.randint(k, (), 1, horizon + 1))(step_keys)
        led = jax.tree.map(lambda x: jax.lax.stop_gradient(x[steps, jnp.arange(n)]), traj.latents)
        return jax.tree.map(lambda a, b: a.at[rows].set(b.astype(a.dtype)), starts, led)

    def update_safe(
        self, state: AgentState, posterior: Latent, key: jax.Array, batch: dict | None = None
    ) -> tuple[AgentState, dict]:
        """Safe actor (λ_p·C^λ − imitation − η·H, and − w·V^λ_r/scale at `behaviour.safe_reward`
        w > 0) on its own rollouts, then the cost critic (also on the real costs of `batch` when
        `behaviour.replay_critic` > 0)."""
        starts, rollout_keys, imitation = self._safe_inputs(state, posterior, key)
        grads, (metrics, targets, _) = jax.grad(self.behaviour.safe_loss, has_aux=True)(
            state.safe_actor.params,
            self._dynamics(state.world_model.params),
            state.cost_critic.slow_params,
            state.lagrange.multiplier,
            imitation,
            starts,
            rollout_keys,
            self._safe_reward_inputs(state),
        )
        return self._update_actor_critic(state, "safe", grads, metrics, targets, posterior, batch)

    def _safe_reward_inputs(self, state: AgentState) -> tuple | None:
        """safe_loss's `reward` (reward slow critic, return norm), or None at safe_reward 0."""
        if self.config.behaviour.safe_reward > 0:
            return state.reward_critic.slow_params, state.return_norm
        return None

    def update_actors_jointly(
        self,
        state: AgentState,
        posterior: Latent,
        control_key: jax.Array,
        safe_key: jax.Array,
        batch: dict | None = None,
    ) -> tuple[AgentState, dict]:
        """`update_control` then `update_safe` (same keys, same results up to float rounding)
        from one imagination scan over both actors' starts and one gradient of the sum of their
        losses (`behaviour.joint_imagination`). Exact only where the safe actor's imitation term
        does not read the freshly updated control actor: not for imitation = kl or logprob,
        which AgentConfig refuses. With `behaviour.safe_reward` > 0 the safe actor's reward
        term reads the reward critic's slow copy and the return norm from before this step's
        control update (`update_safe` after `update_control` reads them after it)."""
        control_starts, control_keys = self._starts(posterior, control_key)
        safe_starts, safe_keys, imitation = self._safe_inputs(state, posterior, safe_key)
        params = (state.control_actor.params, state.safe_actor.params)
        safe = (state.cost_critic.slow_params, state.lagrange.multiplier, imitation)
        if (reward := self._safe_reward_inputs(state)) is not None:
            safe += (reward,)
        grads, (control_aux, safe_aux) = jax.grad(self.behaviour.joint_loss, has_aux=True)(
            params,
            self._dynamics(state.world_model.params),
            (state.reward_critic.slow_params, state.return_norm),
            safe,
            (control_starts, safe_starts),
            (control_keys, safe_keys),
        )
        control_metrics, return_norm, control_targets, _ = control_aux
        safe_metrics, safe_targets, _ = safe_aux
        state = state.replace(return_norm=return_norm)
        state, control_metrics = self._update_actor_critic(
            state, "control", grads[0], control_metrics, control_targets, posterior, batch
        )
        state, safe_metrics = self._update_actor_critic(
            state, "safe", grads[1], safe_metrics, safe_targets, posterior, batch
        )
        return state, {**control_metrics, **safe_metrics}

    def _update_actor_critic(
        self, state: AgentState, actor: str, grads, metrics: dict, targets, posterior, batch
    ) -> tuple[AgentState, dict]:
        """Apply an actor's gradient (actor = "control" or "safe", averaged over devices), then
        one step of its critic (reward or cost) on `targets` and the replay targets of `batch`."""
        if actor == "control":
            actor_field, critic_field, signal = "control_actor", "reward_critic", "reward"
            scale = self.config.world_model.reward_multiplier
        else:
            actor_field, critic_field, signal, scale = "safe_actor", "cost_critic", "cost", 1.0
        grads = self._mean(grads)
        metrics = {**metrics, f"{actor}/grad_norm": optim.global_norm(grads)}
        part = self._apply(getattr(state, actor_field), grads, self.optimisers["actor"])
        critic = getattr(state, critic_field)
        replay = self._replay_targets(critic, posterior, batch, signal, scale)
        critic, critic_metrics = self._critic_update(critic, targets, signal, replay)
        state = state.replace(**{actor_field: part, critic_field: critic})
        return state, {**metrics, **critic_metrics}

    def update_discriminator(
        self, state: AgentState, posterior: Latent, key: jax.Array
    ) -> tuple[AgentState, dict]:
        """Discriminator: a ~ π_φ (label 1) against a ~ π_ρ (label 0) at the starts [T, B]."""
        starts, keys = self._starts(posterior, key)
        control_keys, safe_keys = split_keys(keys, 2)
        features = self.world_model.features(starts)
        behaviour = self.behaviour
        control_action = behaviour.sample_action(state.control_actor.params, features, control_keys)
        safe_action = behaviour.sample_action(state.safe_actor.params, features, safe_keys)
        grads, metrics = jax.grad(self.discriminator.loss, has_aux=True)(
            state.discriminator.params, features, control_action, safe_action
        )
        grads = self._mean(grads)
        part = self._apply(state.discriminator, grads, self.optimisers["discriminator"])
        return state.replace(discriminator=part), metrics

    def update_lagrange(
        self, state: AgentState, cost_estimate: jax.Array
    ) -> tuple[AgentState, dict]:
        """Dual ascent on λ_p from the episodic cost estimate C_k f32[] (averaged over devices)."""
        cost_estimate = self._mean(jnp.asarray(cost_estimate, jnp.float32))
        lagrange = lagrange_lib.update(state.lagrange, cost_estimate, self.config.lagrange)
        metrics = {"lagrange/lambda": lagrange.multiplier, "lagrange/cost_estimate": cost_estimate}
        return state.replace(lagrange=lagrange), metrics

    def train_step(self, state: AgentState, batch: dict, key: jax.Array) -> tuple[AgentState, dict]:
        """One update of every part on batch [T, B] (interfaces.md); returns (state, metrics).

        Order: world model → control actor + reward critic → safe actor + cost critic →
        discriminator → Lagrange multiplier; each part sees the parts updated before it, except
        that with `behaviour.pre_update_world_model` the behaviour update imagines with the
        world model from before this step's update.
        """
        wm_key, control_key, safe_key, disc_key = jax.random.split(as_key(key), 4)
        updated, posterior, wm_metrics = self.update_world_model(state, batch, wm_key)
        if not self.config.behaviour.pre_update_world_model:
            state = updated
        state, behaviour_metrics = self.update_behaviour(
            state, posterior, batch, (control_key, safe_key, disc_key)
        )
        state = state.replace(world_model=updated.world_model)
        metrics = {**wm_metrics, **behaviour_metrics}
        metrics = self._mean({k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()})
        return state.replace(step=state.step + 1), metrics

    def update_behaviour(
        self, state: AgentState, posterior: Latent, batch: dict, keys: tuple
    ) -> tuple[AgentState, dict]:
        """Everything of `train_step` after the world model, on its posterior [T, B] and batch:
        control actor + reward critic, safe actor + cost critic, discriminator (keys: one each),
        then the Lagrange multiplier. The benchmarks time this as "the behaviour update".
        With `behaviour.joint_imagination` both actors' updates come from one imagination scan
        (`update_actors_jointly`), with the same results up to float rounding."""
        control_key, safe_key, disc_key = keys
        if self.config.behaviour.joint_imagination:
            state, actor_metrics = self.update_actors_jointly(
                state, posterior, control_key, safe_key, batch
            )
        else:
            state, control_metrics = self.update_control(state, posterior, control_key, batch)
            state, safe_metrics = self.update_safe(state, posterior, safe_key, batch)
            actor_metrics = {**control_metrics, **safe_metrics}
        state, disc_metrics = self.update_discriminator(state, posterior, disc_key)
        state, lagrange_metrics = self.update_lagrange(state, batch["cost_estimate"])
        return state, {**actor_metrics, **disc_metrics, **lagrange_metrics}

    def _replay_targets(self, critic: CriticState, posterior: Latent, batch, field: str, scale):
        """The critic's replay targets [T−1, B] along `batch`'s real `field` × scale (the units
        of the world model's head), or None when the replay value loss is off for all critics
        or for this one (`field`, "reward" or "cost", is its name in `replay_critics`)."""
        c = self.config.behaviour
        if batch is None or c.replay_critic == 0 or c.replay_critics not in ("both", field):
            return None
        features = jax.lax.stop_gradient(self.world_model.features(posterior))
        value = self.behaviour.critic_mean(critic.slow_params, features)
        earned = scale * jnp.asarray(batch[field], jnp.float32)
        return replay_targets(
            features,
            earned,
            batch["is_first"],
            batch["is_terminal"],
            value,
            c.discount,
            c.return_lambda,
        )

    def _critic_update(self, critic: CriticState, targets, name: str, replay=None):
        """One critic step on its imagination targets (+ replay_critic × replay targets)."""
        behaviour = self.behaviour

        def loss_fn(params):
            loss = behaviour.critic_loss(params, targets)
            aux = {f"{name}_critic/loss": loss}  # the imagination loss alone
            if replay is None:
                return loss, aux
            replay_loss = behaviour.critic_loss(params, replay)
            aux = {
                **aux,
                f"{name}_critic/replay_loss": replay_loss,
                f"{name}_critic/replay_value": jnp.sum(replay.weight * replay.returns)
                / jnp.maximum(jnp.sum(replay.weight), 1.0),
            }
            return loss + self.config.behaviour.replay_critic * replay_loss, aux

        (_, loss_metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(critic.params)
        grads = self._mean(grads)
        critic = self._apply(critic, grads, self.optimisers["critic"])
        rate = self.config.behaviour.slow_critic_rate
        slow = jax.tree.map(
            lambda s, p: (1 - rate) * s + rate * p, critic.slow_params, critic.params
        )
        metrics = {
            f"{name}_critic/value": targets.returns.mean(),
            f"{name}_critic/grad_norm": optim.global_norm(grads),
            **loss_metrics,
        }
        return critic.replace(slow_params=slow), metrics

    # --------------------------------------------------------------- devices

    def pmap_train_step(self):
        """train_step pmapped over axis "devices": (state[D], batch[D, T, B/D], key[D])."""
        agent = self if self.axis_name == "devices" else Agent(self.config, "devices")
        return parallel.pmap(agent.train_step, axis_name="devices")

    @staticmethod
    def split_batch(batch: dict, num_devices: int) -> dict:
        """Global batch [T, B] → [D, T, B/D] per field; cost_estimate f32[] → f32[D]."""
        out = {}
        for name, value in batch.items():
            value = jnp.asarray(value)
            if value.ndim == 0:
                out[name] = jnp.broadcast_to(value, (num_devices,))
                continue
            T, B = value.shape[:2]
            if B % num_devices:
                raise ValueError(
                    f"batch[{name!r}]: batch size {B} is not divisible by {num_devices} devices"
                )
            value = value.reshape((T, num_devices, B // num_devices) + value.shape[2:])
            out[name] = jnp.moveaxis(value, 1, 0)
        return out

    @staticmethod
    def replicate(tree, num_devices: int):
        """Copy every leaf onto a leading device axis of size D (for pmap inputs)."""
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (num_devices,) + jnp.shape(x)), tree)
