"""The jit-compiled training chunk: ``lax.scan`` over env step + buffer insert + SAC update,
ending in a deterministic evaluation. Unbatched here; the runner vmaps it over seeds.

    trainer = make_train(config)
    state = trainer.init(jax.random.PRNGKey(0))
    state, metrics = trainer.train_chunk(state)
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from autosafe_jax import buffer as replay
from autosafe_jax.config import TrainConfig
from autosafe_jax.methods import Method, method_of
from autosafe_jax.policy import SafetyConstants, policy_action
from autosafe_jax.sac import Agent, AgentState, Transition, make_agent
from autosafe_jax.tasks import build_task
from envs_mjx.base import AutoResetWrapper, EnvState, SafeEnv

# Codes for the first non-finite quantity a seed met (``TrainState.nan_what``).
NAN_QUANTITIES = ("none", "critic_loss", "actor_loss", "alpha", "cost_critic_loss", "parameters")

# Per-step quantities a chunk sums over its steps (its metrics are means or totals of these).
STEP_SUMS = (
    "critic_loss",
    "actor_loss",
    "entropy",
    "learning",
    "lam",
    "T",
    "lam_above_half",
    "intervened",
    "risk",
    "infeasible",
    "correction",
    "cost",
    "cost_critic_loss",
    "ended",
    "ended_return",
)


@struct.dataclass
class TrainState:
    """Everything one seed's run needs to resume exactly.

    agent: parameters, targets, optimiser states, log(alpha); buffer: the replay ring;
    env_state: the (auto-resetting) environment; key: the PRNG key; step: env steps done;
    episodes / violations: finished training episodes and those that ended in a violation
    (cumulative); episode_return: running return of the current training episode;
    nan_step / nan_what: first step with a non-finite quantity (-1 / 0 when none).
    """

    agent: AgentState
    buffer: replay.BufferState
    env_state: EnvState
    key: jax.Array
    step: jax.Array
    episodes: jax.Array
    violations: jax.Array
    episode_return: jax.Array
    nan_step: jax.Array
    nan_what: jax.Array


class RunParts(NamedTuple):
    """The static pieces a run's pure functions are bound to (``make_train``)."""

    config: TrainConfig
    method: Method
    env: SafeEnv
    train_env: AutoResetWrapper
    constants: SafetyConstants
    agent: Agent
    obs_size: int
    action_size: int


class Trainer(NamedTuple):
    """Pure functions and constants of one configured run (one seed; vmap for more)."""

    config: TrainConfig
    env: SafeEnv
    constants: SafetyConstants
    agent: Agent
    init: Callable[[jax.Array], TrainState]
    train_chunk: Callable[[TrainState], tuple[TrainState, dict[str, jax.Array]]]
    evaluate: Callable[..., dict[str, jax.Array]]
    zero_sums: Callable[[], dict[str, jax.Array]]
    train_segment: Callable[..., tuple[TrainState, dict[str, jax.Array]]]
    finish_chunk: Callable[..., tuple[TrainState, dict[str, jax.Array]]]


def make_train(config: TrainConfig, method: Method | None = None) -> Trainer:
    """Build the pure training functions for ``config`` (loads the task's envelope once).

    ``method`` (default: the registry's ``config.method``) may be a ``stack_methods`` grid."""
    method = method_of(config) if method is None else method
    env, constants = build_task(config, method.needs_envelope)
    parts = RunParts(
        config=config,
        method=method,
        env=env,
        train_env=AutoResetWrapper(env),
        constants=constants,
        agent=make_agent(config, method, constants),
        # The networks see the env's observation plus the method's extra features (AdaLam's lam).
        obs_size=int(env.observation_size) + method.obs_extra,
        action_size=int(env.action_size),
    )
    return Trainer(
        config=config,
        env=env,
        constants=constants,
        agent=parts.agent,
        init=partial(init_run, parts),
        train_chunk=partial(train_chunk, parts),
        evaluate=partial(evaluate, parts),
        zero_sums=zero_sums,
        train_segment=partial(train_segment, parts),
        finish_chunk=partial(finish_chunk, parts),
    )


def progress_of(config: TrainConfig, step: jax.Array) -> jax.Array:
    """() training progress in [0, 1] (drives the methods' schedules)."""
    return jnp.minimum(step.astype(jnp.float32) / config.total_steps, 1.0)


def init_run(parts: RunParts, key: jax.Array) -> TrainState:
    """A fresh run from PRNG key ``key``."""
    config, method = parts.config, parts.method
    k_agent, k_env, k_run = jax.random.split(key, 3)
    env_state = parts.train_env.reset(k_env)
    agent_state = parts.agent.init(k_agent, parts.obs_size, parts.action_size)
    obs = method.observe(env_state.obs, agent_state.method_state, jnp.float32(0.0))
    example = Transition(
        obs=obs,
        safety_state=env_state.safety_state,
        action=jnp.zeros((parts.action_size,), jnp.float32),
        reward=jnp.float32(0.0),
        discount=jnp.float32(1.0),
        next_obs=obs,
        next_safety_state=env_state.safety_state,
        cost=jnp.float32(0.0),
    )
    return TrainState(
        agent=agent_state,
        buffer=replay.init(example, config.buffer_size),
        env_state=env_state,
        key=k_run,
        step=jnp.int32(0),
        episodes=jnp.int32(0),
        violations=jnp.int32(0),
        episode_return=jnp.float32(0.0),
        nan_step=jnp.int32(-1),
        nan_what=jnp.int32(0),
    )


def explore(
    parts: RunParts,
    agent_state: AgentState,
    obs: jax.Array,
    env_state: EnvState,
    key: jax.Array,
    uniform: jax.Array,
    warming_up: jax.Array,
    progress: jax.Array,
) -> tuple[jax.Array, dict[str, jax.Array], dict[str, jax.Array]]:
    """Exploration action: during warm-up ``a_theta`` is uniform in the action box (with
    ``warmup_actions="uniform"``) or the actor's own sample ("policy"), and either way the
    method composes the executed action (AutoSafe stays safe).
    obs: what the networks see. Returns (action, extras, step metrics)."""
    warmup = (uniform, warming_up) if parts.config.warmup_actions == "uniform" else None
    action, _, extras, step_metrics = policy_action(
        parts.agent.actor,
        parts.method,
        parts.constants,
        agent_state.actor_params,
        obs,
        env_state.safety_state,
        key,
        method_state=agent_state.method_state,
        progress=progress,
        warmup=warmup,
    )
    return action, extras, step_metrics


def env_transition(
    parts: RunParts, ts: TrainState, obs: jax.Array, action: jax.Array, progress: jax.Array
) -> tuple[EnvState, Transition]:
    """Step the auto-resetting env with ``action`` from ``obs`` (what the networks saw): the
    next env state and the transition to store (reward and cost as the method shapes them)."""
    method, ms, env_state = parts.method, ts.agent.method_state, ts.env_state
    next_env = parts.train_env.step(env_state, action)
    final_e = next_env.info["final_safety_state"]
    e = env_state.safety_state
    transition = Transition(
        obs=obs,
        safety_state=env_state.safety_state,
        action=action,
        reward=method.shape_reward(next_env.reward, e, final_e, parts.constants, ms),
        discount=1.0 - next_env.violation,
        # The same method state (e.g. AdaLam's lam) for both ends of the transition.
        next_obs=method.observe(next_env.info["final_obs"], ms, progress),
        next_safety_state=final_e,
        cost=method.cost(next_env.violation, e, final_e, parts.constants, ms),
    )
    return next_env, transition


def learn(
    parts: RunParts,
    ts: TrainState,
    k_sample: jax.Array,
    k_update: jax.Array,
    warming_up: jax.Array,
    progress: jax.Array,
) -> tuple[AgentState, Any, jax.Array]:
    """One update on a batch from the ring (drawn with ``k_sample``), kept only once warm-up
    is over and the ring can fill a batch: (agent state, the update's info, learning ())."""
    config = parts.config
    batch = replay.sample(ts.buffer, k_sample, config.batch_size)
    learning = jnp.logical_and(~warming_up, replay.can_sample(ts.buffer, config.batch_size))
    new_agent, info = parts.agent.update(ts.agent, batch, k_update, progress)
    agent_state = jax.tree.map(lambda new, old: jnp.where(learning, new, old), new_agent, ts.agent)
    return agent_state, info, learning


def first_nan(ts: TrainState, info: Any, learning: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(nan_step, nan_what) after this step: the first step and quantity (``NAN_QUANTITIES``)
    at which an update's scalar was non-finite, kept once set."""
    losses = (info.critic_loss, info.actor_loss, info.alpha, info.cost_critic_loss)
    bad = jnp.stack([~jnp.isfinite(x) for x in losses]) & learning
    record = jnp.logical_and(jnp.any(bad), ts.nan_step < 0)
    nan_step = jnp.where(record, ts.step, ts.nan_step)
    return nan_step, jnp.where(record, jnp.argmax(bad) + 1, ts.nan_what)


def step_record(
    info: Any,
    learning: jax.Array,
    extras: dict[str, jax.Array],
    step_metrics: dict[str, jax.Array],
    transition: Transition,
    ended: jax.Array,
    episode_return: jax.Array,
) -> dict[str, jax.Array]:
    """One step's entries of ``STEP_SUMS`` but lam_above_half (added per segment), () each;
    the losses count only when the update was kept."""
    learn_f = learning.astype(jnp.float32)
    return {
        "critic_loss": info.critic_loss * learn_f,
        "actor_loss": info.actor_loss * learn_f,
        "entropy": info.entropy * learn_f,
        "learning": learn_f,
        "lam": extras["lam"],
        "T": extras["T"],
        "risk": extras["risk"],
        "intervened": extras["intervened"],
        "infeasible": step_metrics["infeasible"],
        "correction": jnp.linalg.norm(transition.action - extras["a_theta"]),
        "cost": transition.cost,
        "cost_critic_loss": info.cost_critic_loss * learn_f,
        "ended": ended.astype(jnp.float32),
        "ended_return": jnp.where(ended, episode_return, 0.0),
    }


def one_step(
    parts: RunParts, carry: tuple[TrainState, Transition], index: jax.Array
) -> tuple[tuple[TrainState, Transition], dict[str, jax.Array]]:
    """One env step + one update; the transition goes into the staging block at ``index``
    (``ts.buffer`` is only read here, so XLA keeps it in place)."""
    config, c = parts.config, parts.constants
    ts, staged = carry
    key, k_act, k_warm, k_sample, k_update = jax.random.split(ts.key, 5)
    warming_up = ts.step < config.warmup_steps
    uniform = jax.random.uniform(k_warm, (parts.action_size,), minval=c.low, maxval=c.high)
    progress = progress_of(config, ts.step)
    obs = parts.method.observe(ts.env_state.obs, ts.agent.method_state, progress)
    action, extras, step_metrics = explore(
        parts, ts.agent, obs, ts.env_state, k_act, uniform, warming_up, progress
    )
    next_env, transition = env_transition(parts, ts, obs, action, progress)
    staged = jax.tree.map(
        lambda block, x: jax.lax.dynamic_update_index_in_dim(block, x, index, 0),
        staged,
        transition,
    )
    agent_state, info, learning = learn(parts, ts, k_sample, k_update, warming_up, progress)
    ended = next_env.done > 0.5
    episode_return = ts.episode_return + next_env.reward
    nan_step, nan_what = first_nan(ts, info, learning)
    new_ts = TrainState(
        agent=agent_state,
        buffer=ts.buffer,
        env_state=next_env,
        key=key,
        step=ts.step + 1,
        episodes=ts.episodes + ended.astype(jnp.int32),
        violations=ts.violations + (next_env.violation > 0.5).astype(jnp.int32),
        episode_return=jnp.where(ended, 0.0, episode_return),
        nan_step=nan_step,
        nan_what=nan_what,
    )
    out = step_record(info, learning, extras, step_metrics, transition, ended, episode_return)
    return (new_ts, staged), out


def one_block(parts: RunParts, ts: TrainState, _: Any) -> tuple[TrainState, dict[str, jax.Array]]:
    """``config.insert_block`` steps, then the staged transitions go into the ring."""
    block = parts.config.insert_block
    staged = jax.tree.map(
        lambda leaf: jnp.zeros((block, *leaf.shape[1:]), leaf.dtype), ts.buffer.data
    )
    (ts, staged), out = jax.lax.scan(partial(one_step, parts), (ts, staged), jnp.arange(block))
    return ts.replace(buffer=replay.add_block(ts.buffer, staged)), out


def evaluate(
    parts: RunParts,
    actor_params: Any,
    key: jax.Array,
    method_state: Any = None,
    progress: jax.Array | float = 0.0,
) -> dict[str, jax.Array]:
    """Deterministic episodes (``config.eval_episodes`` in parallel, full length) with the
    method's state and schedules at ``progress`` (defaults: its initial state, 0).

    Returns mean return, number of episodes that ended in a violation, and mean lam: each
    episode's lam summed over its steps and divided by ``episode_length`` (an episode that ended
    early counts zero for the steps it did not run), averaged over the episodes.
    """
    config, method, env = parts.config, parts.method, parts.env
    method_state = method.init_state() if method_state is None else method_state
    progress = jnp.asarray(progress, jnp.float32)
    keys = jax.random.split(key, config.eval_episodes)
    start = jax.vmap(env.reset)(keys)

    def body(carry, _):
        state, alive, ret, violated, lam_sum = carry
        obs = method.observe(state.obs, method_state, progress)
        action, _, extras = parts.agent.draw(
            actor_params, obs, state.safety_state, key, True, method_state, progress
        )
        nxt = jax.vmap(env.step)(state, action)
        # Select, not multiply: nothing of a finished episode may reach the sums (0 * NaN).
        running = alive > 0.5
        ret = ret + jnp.where(running, nxt.reward, 0.0)
        lam_sum = lam_sum + jnp.where(running, extras["lam"], 0.0)
        violated = jnp.maximum(violated, jnp.where(running, nxt.violation, 0.0))
        alive = jnp.where(running, 1.0 - nxt.done, 0.0)
        return (nxt, alive, ret, violated, lam_sum), None

    n = config.eval_episodes
    zeros = jnp.zeros((n,), jnp.float32)
    carry = (start, jnp.ones((n,), jnp.float32), zeros, zeros, zeros)
    (_, _, ret, violated, lam_sum), _ = jax.lax.scan(
        body, carry, None, length=config.episode_length
    )
    return {
        "eval_return": jnp.mean(ret),
        "eval_violations": jnp.sum(violated),
        "eval_lam": jnp.mean(lam_sum) / config.episode_length,
    }


def zero_sums() -> dict[str, jax.Array]:
    """Running per-step sums of a chunk before its first step (see ``train_segment``)."""
    return {name: jnp.float32(0.0) for name in STEP_SUMS}


def train_segment(
    parts: RunParts, ts: TrainState, sums: dict[str, jax.Array]
) -> tuple[TrainState, dict[str, jax.Array]]:
    """``config.segment_steps`` env steps with updates; ``sums`` gains their per-step
    sums (every entry of ``STEP_SUMS``, () each)."""
    config = parts.config
    ts, per_block = jax.lax.scan(
        partial(one_block, parts), ts, None, length=config.segment_steps // config.insert_block
    )
    per_step = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), per_block)
    per_step["lam_above_half"] = (per_step["lam"] > 0.5).astype(jnp.float32)
    return ts, {name: sums[name] + jnp.sum(per_step[name]) for name in STEP_SUMS}


def finish_chunk(
    parts: RunParts, ts: TrainState, sums: dict[str, jax.Array]
) -> tuple[TrainState, dict[str, jax.Array]]:
    """End a chunk whose steps added up to ``sums``: one evaluation, the parameter check,
    and the chunk's metrics (scalars)."""
    eval_key = jax.random.fold_in(ts.key, ts.step)
    eval_metrics = evaluate(
        parts,
        ts.agent.actor_params,
        eval_key,
        ts.agent.method_state,
        progress_of(parts.config, ts.step),
    )
    ts = flag_bad_parameters(ts)
    return ts, chunk_metrics(parts, ts, sums, eval_metrics)


def chunk_metrics(
    parts: RunParts,
    ts: TrainState,
    sums: dict[str, jax.Array],
    eval_metrics: dict[str, jax.Array],
) -> dict[str, jax.Array]:
    """The metric row of a chunk from its per-step sums, its end state and evaluation."""
    learned = jnp.maximum(sums["learning"], 1.0)
    finished = sums["ended"]

    def mean(name: str) -> jax.Array:
        return sums[name] / parts.config.chunk_steps

    return {
        "step": ts.step,
        "episodes": ts.episodes,
        "train_violations": ts.violations,
        "train_return": sums["ended_return"] / jnp.maximum(finished, 1.0),
        "train_episodes_in_chunk": finished,
        "critic_loss": sums["critic_loss"] / learned,
        "actor_loss": sums["actor_loss"] / learned,
        "entropy": sums["entropy"] / learned,
        "alpha": jnp.exp(ts.agent.log_alpha),
        "lam_mean": mean("lam"),
        "T_mean": mean("T"),
        "lam_above_half": mean("lam_above_half"),
        "intervention_rate": mean("intervened"),
        "risk_mean": mean("risk"),
        # Method-specific (zeros where not applicable): CBF infeasible QPs and correction
        # size ||a - a_theta|| (any method), the Lagrangian dual variable and cost critic,
        # the per-step cost rate (envelope exits, recorded for every method).
        "infeasible_steps": sums["infeasible"],
        "correction_mean": mean("correction"),
        "dual": parts.method.cost_weight(ts.agent.method_state),
        "cost_rate": mean("cost"),
        "cost_critic_loss": sums["cost_critic_loss"] / learned,
        "nan_step": ts.nan_step,
        "nan_what": ts.nan_what,
        **eval_metrics,
    }


def flag_bad_parameters(ts: TrainState) -> TrainState:
    """Record the first step at which a learned parameter is non-finite."""
    learned = (
        ts.agent.actor_params,
        ts.agent.critic_params,
        ts.agent.cost_critic_params,
        ts.agent.method_state,
    )
    params_ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(learned)]))
    params_bad = jnp.logical_and(~params_ok, ts.nan_step < 0)
    return ts.replace(
        nan_step=jnp.where(params_bad, ts.step, ts.nan_step),
        nan_what=jnp.where(params_bad, len(NAN_QUANTITIES) - 1, ts.nan_what),
    )


def train_chunk(parts: RunParts, ts: TrainState) -> tuple[TrainState, dict[str, jax.Array]]:
    """``config.chunk_steps`` env steps with updates, then one evaluation (the segments
    and the end of a chunk in one program; the host loop calls them separately)."""

    def segment(carry, _):
        return train_segment(parts, *carry), None

    segments = parts.config.chunk_steps // parts.config.segment_steps
    (ts, sums), _ = jax.lax.scan(segment, (ts, zero_sums()), None, length=segments)
    return finish_chunk(parts, ts, sums)
