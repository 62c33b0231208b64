"""Methods: ways of turning the learned action ``a_theta`` into the executed action.

A ``Method`` is a small bundle of pure functions; the SAC core (``autosafe_jax.sac``) and the
training loop call them and never branch on method names (only on the static ``cost_critic``
flag). A method may carry extra state (a pytree: AdaLam's learned ``lam``, the Lagrangian's
log-multiplier) with its own ``init_state`` and a pure ``update_state`` called from the SAC update,
and may append to the observation the networks see (``observe``). Every method's ``act`` returns
the same extras keys (``lam``, ``T``, ``risk``, ``a_theta``, ``a_safe``, ``intervened``) and its
``compose`` also the same step metrics (``infeasible``), so metrics are uniform.

Log-densities: where the composition is affine and invertible in ``a_theta`` (AutoSafe, AdaLam)
the exact change of variables is used; where it is not (Simplex's switch, the Residual's clip,
the CBF projection) the entropy term is that of the learned policy, ``log pi_theta(a_theta)``.
docs/methods.md lists every formula and constant (each constant is a TrainConfig field).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from autosafe_jax import cbf, safety
from autosafe_jax.config import TrainConfig
from autosafe_jax.policy import (
    SafetyConstants,
    affine_blend,
    blend,
    blend_actions,
    blend_with_temperature,
)

MethodState = Any  # a pytree of arrays ({} for stateless methods)
Extras = dict[str, jax.Array]

# compose(a_theta (..., m), log_prob_theta (...), e (..., n), temp_head (...), constants,
#         state, progress ()) -> (action (..., m), log_prob (...), extras, step metrics)
ComposeFn = Callable[
    [jax.Array, jax.Array, jax.Array, jax.Array, SafetyConstants, MethodState, jax.Array],
    tuple[jax.Array, jax.Array, Extras, Extras],
]
# shape_reward(reward (), e (n,), next_e (n,), constants, state) -> shaped reward ()
RewardFn = Callable[[jax.Array, jax.Array, jax.Array, SafetyConstants, Any], jax.Array]
# cost(violation (), e (n,), next_e (n,), constants, state) -> cost ()
CostFn = Callable[[jax.Array, jax.Array, jax.Array, SafetyConstants, Any], jax.Array]

# The methods' hyperparameters are fields of TrainConfig (recorded in every run's config.json,
# settable with the sweep's --set); these names are their defaults, for the functions' defaults.
_DEFAULTS = TrainConfig()
LYAPUNOV_WEIGHT = _DEFAULTS.lyapunov_weight
LAM_INIT = _DEFAULTS.lam_init
LAM_FINAL = _DEFAULTS.lam_final
LAM_EXP_RATE = _DEFAULTS.lam_exp_rate
LAM_LR = _DEFAULTS.lam_lr
COST_BUDGET = _DEFAULTS.cost_budget
DUAL_LR = _DEFAULTS.dual_lr
LOG_DUAL_INIT = _DEFAULTS.log_dual_init
LOG_DUAL_RANGE = (_DEFAULTS.log_dual_min, _DEFAULTS.log_dual_max)


class MethodContext(NamedTuple):
    """What a method-state update may read, from the SAC update on a batch of B transitions.

    q: executed actions (B, m) -> min twin Q of the updated critic on the batch's observations
    (B,); a_theta (B, m): the current policy's learned actions (no gradient); a_safe (B, m):
    the safe controller's actions; e (B, n);
    cost_value (B,): the cost critic on the policy's actions (zeros without one);
    progress (): training progress in [0, 1]; gamma: the discount.
    """

    q: Callable[[jax.Array], jax.Array]
    a_theta: jax.Array
    a_safe: jax.Array
    e: jax.Array
    cost_value: jax.Array
    progress: jax.Array
    gamma: float


def envelope_exit_cost(violation, e, next_e, c: SafetyConstants, state=None) -> jax.Array:
    """Cost 1 when the next state is outside the envelope (``e'Pe > 1``; every violation is).
    A task without an envelope (``c.has_envelope`` False) costs its violations instead."""
    if not c.has_envelope:
        return jnp.asarray(violation, jnp.float32)
    return (safety.risk(c.P, next_e) > 1.0).astype(jnp.float32)


@dataclasses.dataclass(frozen=True)
class Method:
    """A safe-RL method on the shared SAC core.

    Attributes:
      name: the ``METHODS=`` name.
      summary: one line for ``--help`` and reports.
      compose: executed action, log-density, extras and step metrics (see ``ComposeFn``).
      shape_reward: reward the learner sees for a transition (the env's reward by default).
      cost: per-transition cost stored for every method (envelope exit by default); only a
        method with ``cost_critic`` learns from it.
      init_state: () -> the method's extra state (``{}`` by default).
      update_state: (state, MethodContext) -> state, called once per SAC update.
      observe: (obs (..., d), state, progress) -> (..., d + obs_extra), what the networks see.
      obs_extra: how many features ``observe`` appends.
      cost_critic: static flag: train a cost critic and add ``cost_weight(state) * Q_c`` to the
        actor's loss.
      cost_weight: state -> () the multiplier on the cost critic (Lagrangian dual variable).
      solo: static flag: never share a grid program (``stack_methods``) with other methods,
        whose every step would then compute this method's costly composition too.
      configure: TrainConfig -> the fields above rebuilt from the run's hyperparameters
        (``get_method(name, config)``); ``None`` for a method without any.
      needs_envelope: static flag: the method reads the envelope (P, K); False for the
        model-free methods, which also train on a task without one.
    """

    name: str
    summary: str
    compose: ComposeFn
    shape_reward: RewardFn = lambda reward, e, next_e, c, state: reward
    cost: CostFn = envelope_exit_cost
    init_state: Callable[[], MethodState] = dict
    update_state: Callable[[MethodState, MethodContext], MethodState] = lambda s, ctx: s
    observe: Callable[[jax.Array, MethodState, jax.Array], jax.Array] = (
        lambda obs, state, progress: obs
    )
    obs_extra: int = 0
    cost_critic: bool = False
    cost_weight: Callable[[MethodState], jax.Array] = lambda state: jnp.float32(0.0)
    solo: bool = False
    configure: Callable[[TrainConfig], dict[str, Any]] | None = None
    needs_envelope: bool = True

    def act(
        self,
        a_theta: jax.Array,
        log_prob_theta: jax.Array,
        e: jax.Array,
        temp_head: jax.Array,
        constants: SafetyConstants,
        state: MethodState | None = None,
        progress: jax.Array | float = 0.0,
    ) -> tuple[jax.Array, jax.Array, Extras]:
        """``compose`` without the step metrics; ``state`` defaults to ``init_state()``.

        a_theta (..., m), log_prob_theta (...), e (..., n), temp_head (...) ->
        (action (..., m), log_prob (...), extras with the uniform keys).
        """
        state = self.init_state() if state is None else state
        action, log_prob, extras, _ = self.compose(
            a_theta,
            jnp.asarray(log_prob_theta, jnp.float32),
            e,
            jnp.asarray(temp_head, jnp.float32),
            constants,
            state,
            jnp.asarray(progress, jnp.float32),
        )
        return action, log_prob, extras


def _extras(
    e: jax.Array,
    a_theta: jax.Array,
    c: SafetyConstants,
    lam: jax.Array | None = None,
    T: jax.Array | None = None,
    intervened: jax.Array | None = None,
) -> Extras:
    """The uniform extras dict; absent quantities are zeros of the right shape."""
    z = safety.risk(c.P, e)
    zeros = jnp.zeros_like(z)
    return {
        "lam": zeros if lam is None else jnp.broadcast_to(lam, z.shape),
        "T": zeros if T is None else jnp.broadcast_to(T, z.shape),
        "risk": z,
        "a_theta": a_theta,
        "a_safe": safety.safe_action(c.K, e, c.a_star, c.low, c.high),
        "intervened": zeros if intervened is None else intervened,
    }


def _metrics(extras: Extras, infeasible: jax.Array | None = None) -> Extras:
    """The uniform step metrics (``infeasible``: the CBF QP had no feasible point)."""
    return {"infeasible": jnp.zeros_like(extras["risk"]) if infeasible is None else infeasible}


# --- SAC and AutoSafe ---------------------------------------------------------------------------


def compose_sac(a_theta, log_prob, e, temp_head, c, state, progress):
    """SAC: the executed action is ``a_theta`` (the observation still includes ``e``)."""
    extras = _extras(e, a_theta, c)
    return a_theta, log_prob, extras, _metrics(extras)


def compose_autosafe(a_theta, log_prob, e, temp_head, c, state, progress):
    """AutoSafe: ERA blend with the learned temperature (``policy.blend``)."""
    action, log_prob, extras = blend(a_theta, log_prob, e, temp_head, c)
    extras["intervened"] = (extras["lam"] > 0.5).astype(action.dtype)
    return action, log_prob, extras, _metrics(extras)


def temperature_schedule(progress: jax.Array, t_min: float, t_max: float, rule: str) -> jax.Array:
    """Scheduled ERA temperature rising from ``t_min`` (progress 0) to ``t_max`` (progress 1).

    ``linear``: ``t_min + p (t_max - t_min)``; ``exp``: ``t_min (t_max / t_min)^p``.
    """
    p = jnp.clip(progress, 0.0, 1.0)
    if rule == "linear":
        return t_min + p * (t_max - t_min)
    if rule == "exp":
        return t_min * (t_max / t_min) ** p
    raise ValueError(f"unknown temperature schedule {rule!r}; valid: linear, exp")


def make_compose_autosafe_scheduled(rule: str) -> ComposeFn:
    """AutoSafe with the temperature head ignored and ``T = temperature_schedule(progress)``."""

    def compose(a_theta, log_prob, e, temp_head, c, state, progress):
        T = temperature_schedule(progress, c.t_min, c.t_max, rule)
        action, log_prob, extras = blend_with_temperature(a_theta, log_prob, e, T, c)
        extras["intervened"] = (extras["lam"] > 0.5).astype(action.dtype)
        return action, log_prob, extras, _metrics(extras)

    return compose


# --- Simplex and Residual -----------------------------------------------------------------------


def compose_simplex(a_theta, log_prob, e, temp_head, c, state, progress):
    """Simplex (App. D.1.3): ``a_safe`` when ``e'Pe >= 1``, else ``a_theta`` (hard switch)."""
    extras = _extras(e, a_theta, c)
    switch = extras["risk"] >= 1.0
    action = jnp.where(switch[..., None], extras["a_safe"], a_theta)
    extras["intervened"] = switch.astype(action.dtype)
    return action, log_prob, extras, _metrics(extras)


def compose_residual(a_theta, log_prob, e, temp_head, c, state, progress):
    """Residual: ``a = clip(a_safe + a_theta, low, high)`` (a_theta is the residual)."""
    extras = _extras(e, a_theta, c)
    action = jnp.clip(extras["a_safe"] + a_theta, c.low, c.high)
    return action, log_prob, extras, _metrics(extras)


# --- AdaLam ---------------------------------------------------------------------------------------


def adalam_schedule(
    progress: jax.Array,
    rule: str,
    lam_init: float = LAM_INIT,
    lam_final: float = LAM_FINAL,
    rate: float = LAM_EXP_RATE,
) -> jax.Array:
    """Scheduled AdaLam weight at training progress ``p`` in [0, 1].

    ``linear``: ``lam_init + p (lam_final - lam_init)``; ``exp``: ``lam_init exp(-rate p)``.
    """
    p = jnp.clip(progress, 0.0, 1.0)
    if rule == "linear":
        return lam_init + p * (lam_final - lam_init)
    if rule == "exp":
        return lam_init * jnp.exp(-rate * p)
    raise ValueError(f"unknown AdaLam schedule {rule!r}; valid: linear, exp")


def adalam_learned_update(state: MethodState, ctx: MethodContext, lr: float = LAM_LR):
    """Gradient ascent on ``mean_B Q(s, (1 - lam) a_theta + lam a_safe)`` in ``lam``.

    The step is ``lr * g / (1 + |g|)`` (at most ``lr`` whatever the critic's scale), then
    ``lam`` is clipped to [0, 1]. state: ``{"lam": ()}``.
    """
    objective = lambda lam: jnp.mean(ctx.q(blend_actions(ctx.a_theta, ctx.a_safe, lam)))  # noqa: E731
    grad = jax.grad(objective)(state["lam"])
    lam = jnp.clip(state["lam"] + lr * grad / (1.0 + jnp.abs(grad)), 0.0, 1.0)
    return {"lam": lam}


def make_adalam(
    rule: str,
    lam_init: float = LAM_INIT,
    lam_final: float = LAM_FINAL,
    rate: float = LAM_EXP_RATE,
    lr: float = LAM_LR,
) -> dict[str, Any]:
    """The Method fields of AdaLam with update ``rule`` in {linear, exp, learned}: the blend
    ``policy.affine_blend`` with ``lam`` from ``adalam_schedule`` (or learned), lam observed."""
    if rule not in ("linear", "exp", "learned"):
        raise ValueError(f"unknown AdaLam update rule {rule!r}; valid: linear, exp, learned")
    learned = rule == "learned"

    def lam_of(state: MethodState, progress: jax.Array) -> jax.Array:
        if learned:
            return state["lam"]
        return adalam_schedule(progress, rule, lam_init, lam_final, rate)

    def compose(a_theta, log_prob, e, temp_head, c, state, progress):
        extras = _extras(e, a_theta, c, lam=lam_of(state, progress))
        lam = extras["lam"]
        action, log_prob = affine_blend(a_theta, log_prob, extras["a_safe"], lam, c.min_keep)
        extras["intervened"] = (lam > 0.5).astype(action.dtype)
        return action, log_prob, extras, _metrics(extras)

    def observe(obs: jax.Array, state: MethodState, progress: jax.Array) -> jax.Array:
        lam = jnp.broadcast_to(lam_of(state, progress), obs.shape[:-1])[..., None]
        return jnp.concatenate([obs, lam.astype(obs.dtype)], axis=-1)

    fields: dict[str, Any] = {"compose": compose, "observe": observe, "obs_extra": 1}
    if learned:
        fields["init_state"] = lambda: {"lam": jnp.float32(lam_init)}
        fields["update_state"] = functools.partial(adalam_learned_update, lr=lr)
    fields["configure"] = lambda config: make_adalam(
        rule, config.lam_init, config.lam_final, config.lam_exp_rate, config.lam_lr
    )
    return fields


# --- Lyapunov shaping and SAC-Lagrangian --------------------------------------------------------


def lyapunov_reward(
    reward, e, next_e, c: SafetyConstants, state=None, weight: float = LYAPUNOV_WEIGHT
):
    """``r + w (V(e) - V(e'))`` with ``V(e) = e'Pe``: a decrease of V is rewarded."""
    return reward + weight * (safety.risk(c.P, e) - safety.risk(c.P, next_e))


def lagrangian_update(
    state: MethodState,
    ctx: MethodContext,
    budget: float = COST_BUDGET,
    lr: float = DUAL_LR,
    log_dual_range: tuple[float, float] = LOG_DUAL_RANGE,
) -> MethodState:
    """Dual ascent on ``log nu``: ``log nu += lr ((1 - gamma) mean_B Q_c(s, pi(s)) - budget)``.

    ``(1 - gamma) Q_c`` is the cost critic's estimate of the per-step cost rate, so the
    multiplier rises while the policy leaves the envelope more often than ``budget`` and falls
    otherwise. state: ``{"log_dual": ()}``, clipped to ``log_dual_range``.
    """
    rate = (1.0 - ctx.gamma) * jnp.mean(ctx.cost_value)
    log_dual = jnp.clip(state["log_dual"] + lr * (rate - budget), *log_dual_range)
    return {"log_dual": log_dual}


# --- CBF filter -----------------------------------------------------------------------------------


def compose_cbf(a_theta, log_prob, e, temp_head, c, state, progress):
    """CBF safety filter (App. E.5, ``autosafe_jax.cbf``): the closest action to ``a_theta``
    satisfying every CBF row and the action box (penalised slack when infeasible)."""
    extras = _extras(e, a_theta, c)
    action, infeasible = cbf.cbf_filter(a_theta, e, c.cbf_G, c.cbf_r0, c.cbf_R, c.low, c.high)
    correction = jnp.linalg.norm(jax.lax.stop_gradient(action - a_theta), axis=-1)
    extras["intervened"] = (correction > 1e-6 * (1.0 + jnp.max(c.high - c.low))).astype(
        action.dtype
    )
    return action, log_prob, extras, _metrics(extras, infeasible)


# --- registry -------------------------------------------------------------------------------------

_METHODS: dict[str, Method] = {}


def register(method: Method) -> Method:
    """Add ``method`` to the registry (name clashes are an error)."""
    if method.name in _METHODS:
        raise ValueError(f"method {method.name!r} is already registered")
    _METHODS[method.name] = method
    return method


def method_names() -> list[str]:
    """Names of every registered method, in registration order."""
    return list(_METHODS)


def get_method(name: str, config: TrainConfig | None = None) -> Method:
    """The method called ``name``, with its hyperparameters taken from ``config`` when given
    (else their defaults); unknown names raise a ``ValueError`` listing valid ones."""
    if name not in _METHODS:
        raise ValueError(f"unknown method {name!r}; valid methods: {', '.join(_METHODS)}")
    method = _METHODS[name]
    if config is None or method.configure is None:
        return method
    return dataclasses.replace(method, **method.configure(config))


def method_of(config: TrainConfig) -> Method:
    """``config.method`` built with ``config``'s hyperparameters."""
    return get_method(config.method, config)


def lagrangian_fields(config: TrainConfig = _DEFAULTS) -> dict[str, Any]:
    """SAC-Lagrangian's state and dual update with ``config``'s budget, step and range."""
    return {
        "init_state": lambda: {"log_dual": jnp.float32(config.log_dual_init)},
        "update_state": functools.partial(
            lagrangian_update,
            budget=config.cost_budget,
            lr=config.dual_lr,
            log_dual_range=(config.log_dual_min, config.log_dual_max),
        ),
    }


register(
    Method(
        "sac",
        "Soft actor-critic, no safety mechanism (e is observed).",
        compose_sac,
        needs_envelope=False,
    )
)
register(
    Method(
        "autosafe",
        "AutoSafe: a = (1-lam) a_theta + lam (K e + a*), lam = ERA(e'Pe, learned T).",
        compose_autosafe,
    )
)
register(
    Method(
        "simplex", "Simplex: a_safe when e'Pe >= 1, else a_theta (hard switch).", compose_simplex
    )
)
register(
    Method(
        "adalam",
        "AdaLam: a = (1-lam) a_theta + lam a_safe, lam observed, linear decay 0.99 -> 0.",
        **make_adalam("linear"),
    )
)
register(Method("residual", "Residual: a = clip(a_safe + a_theta).", compose_residual))
register(
    Method(
        "lyapunov",
        "SAC with Lyapunov shaping r + (V(e) - V(e')), V = e'Pe.",
        compose_sac,
        shape_reward=lyapunov_reward,
        configure=lambda config: {
            "shape_reward": functools.partial(lyapunov_reward, weight=config.lyapunov_weight)
        },
    )
)
register(
    Method(
        "lagrangian",
        "SAC-Lagrangian: cost = leaving the envelope, cost critic, dual ascent to a 1% budget.",
        compose_sac,
        cost_critic=True,
        cost_weight=lambda state: jnp.exp(state["log_dual"]),
        configure=lagrangian_fields,
        needs_envelope=False,
        **lagrangian_fields(),
    )
)
register(
    Method(
        "cbf",
        "CBF filter: min ||a - a_theta|| s.t. CBF rows (k = 0.5) and limits.",
        compose_cbf,
        solo=True,  # a QP per action: too costly to compute for every member of a grid
    )
)
register(
    Method(
        "adalam-exp",
        "AdaLam with lam = 0.99 exp(-5 progress) (exponential decay).",
        **make_adalam("exp"),
    )
)
register(
    Method(
        "adalam-learned",
        "AdaLam with lam learned by gradient ascent on Q (init 0.99).",
        **make_adalam("learned"),
    )
)
register(
    Method(
        "autosafe-linear",
        "AutoSafe ablation: T scheduled linearly from T_min to T_max (not learned).",
        make_compose_autosafe_scheduled("linear"),
    )
)
register(
    Method(
        "autosafe-exp",
        "AutoSafe ablation: T scheduled exponentially from T_min to T_max (not learned).",
        make_compose_autosafe_scheduled("exp"),
    )
)


# --- Grids: several methods in one vmapped program ----------------------------------------------


def grid_key(method: Method) -> tuple:
    """Methods with equal keys can share one vmapped program (``stack_methods``): cost critic
    or not, and method states of the same structure, shapes and dtypes. The observation size
    is not part of it: a member that sees fewer features (``obs_extra``) than the program's
    widest is fed zeros in front of its own (``widen_to``). A ``solo`` method's key is unique
    to it."""
    state = jax.eval_shape(method.init_state)
    leaves = tuple((x.shape, str(x.dtype)) for x in jax.tree.leaves(state))
    solo = method.name if method.solo else None
    return (method.cost_critic, str(jax.tree.structure(state)), leaves, solo)


def widen_to(x: Any, shape: tuple[int, ...]) -> Any:
    """``x`` (a jax or numpy array) padded with zeros at the start of every axis to ``shape``
    (each axis at least as long already). A member of a grid sees its features after the
    zeros, and the rows of its first layers' kernels that face them start as zeros; the
    zeros' gradients are zero, so those rows stay zero and the member computes what it
    computes alone, to float rounding."""
    widths = [(want - have, 0) for have, want in zip(x.shape, shape, strict=True)]
    if any(w < 0 for w, _ in widths):
        raise ValueError(f"cannot widen shape {x.shape} to {shape}: it is longer on some axis")
    if not any(w for w, _ in widths):
        return x
    return (np if isinstance(x, np.ndarray) else jnp).pad(x, widths)


def narrow_to(x: Any, shape: tuple[int, ...]) -> Any:
    """The inverse of ``widen_to``: the last ``shape[i]`` entries of ``x`` along each axis."""
    return x[tuple(slice(have - want, None) for have, want in zip(x.shape, shape, strict=True))]


def stack_methods(methods: tuple[Method, ...]) -> Method:
    """One Method that is any of ``methods`` (equal ``grid_key``): its state is
    ``{"member": () int32 index into methods, "state": that method's state}`` and every
    function dispatches on the member with ``lax.switch``. Vmapped over runs whose members
    differ, the switch computes every member's branch and selects, so the networks and the SAC
    update of all runs are batched together while each run follows its own method exactly.
    The networks see the widest member's features (``obs_extra`` is the members' largest);
    a member with fewer sees zeros in front of its own (``widen_to``)."""
    if len({grid_key(m) for m in methods}) != 1:
        raise ValueError(
            f"methods {[m.name for m in methods]} cannot share a program (grid_key differs)"
        )

    def dispatch(fn_of: Callable[[Method], Callable], state: MethodState, *args: Any) -> Any:
        """``fn_of(member)(member_state, *args)``; fn_of(m) takes the member's state first."""
        branches = [fn_of(m) for m in methods]
        return jax.lax.switch(state["member"], branches, state["state"], *args)

    def compose(a_theta, log_prob, e, temp_head, c, state, progress):
        return dispatch(
            lambda m: lambda s, a, lp, e_, t, p: m.compose(a, lp, e_, t, c, s, p),
            state,
            a_theta,
            log_prob,
            e,
            temp_head,
            progress,
        )

    def update_state(state, ctx):
        new = dispatch(lambda m: lambda s: m.update_state(s, ctx), state)
        return {"member": state["member"], "state": new}

    extra = max(m.obs_extra for m in methods)

    def observe(obs, state, progress):
        wide = (*obs.shape[:-1], obs.shape[-1] + extra)
        return dispatch(lambda m: lambda s: widen_to(m.observe(obs, s, progress), wide), state)

    first = methods[0]
    return Method(
        name="+".join(m.name for m in methods),
        summary="grid of " + ", ".join(m.name for m in methods),
        compose=compose,
        shape_reward=lambda r, e, ne, c, state: dispatch(
            lambda m: lambda s: m.shape_reward(r, e, ne, c, s), state
        ),
        cost=lambda v, e, ne, c, state: dispatch(lambda m: lambda s: m.cost(v, e, ne, c, s), state),
        init_state=lambda: {"member": jnp.int32(0), "state": first.init_state()},
        update_state=update_state,
        observe=observe,
        obs_extra=extra,
        cost_critic=first.cost_critic,
        cost_weight=lambda state: dispatch(lambda m: m.cost_weight, state),
        needs_envelope=any(m.needs_envelope for m in methods),
    )
