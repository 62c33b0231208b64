"""Top-down picture of one quadruped episode over its terrain with zones A and B.

``python -m envs_mjx.quadruped_plot [--out docs/images/quadruped_delivery.png] [--seed N]
[--run RUN_DIR [--seed-index I]] [--paper-reward]``: one 15-s episode on a random block
terrain (``--seed`` draws it) under a scripted navigator (``navigator_action``: the envelope
action ``K e`` plus a yaw-rate command towards the current goal), or under a trained run's
deterministic policy (``--run``: its newest checkpoint, seed ``I``), the trunk's x-y path
coloured by phase over the heightfield. The return is the task's (``--paper-reward``: App.
D.2.4's, without the route term and the fall's charge).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx.quadruped import (
    HFIELD_CENTRE,
    HFIELD_ELEVATION,
    HFIELD_NCOL,
    HFIELD_NROW,
    HFIELD_SIZE,
    current_goal,
    wrap_angle,
)


def navigator_action(state, gain: jax.Array, params) -> jax.Array:
    """(6,) ``K e`` plus ``alpha_z = 10 * bearing error`` (the controller's yaw-rate damping of
    10/s turns that into a yaw rate equal to the bearing error, clipped by the action limit)."""
    obs = state.obs
    goal = current_goal(state.info["phase"], params)
    rel = goal - obs[0:3]
    err = wrap_angle(jnp.arctan2(rel[1], rel[0]) - obs[5])
    return (gain @ state.safety_state).at[5].add(10.0 * jnp.clip(err, -0.5, 0.5))


def rollout(seed: int = 0, policy=None, paper_reward: bool = False):
    """x-y path (T, 2), phases (T,), violations (T,), rewards (T,) (T policy steps, up to the
    one that ended the episode: ``until_done``) and the heightfield (nrow, ncol) in m, and the
    params, of one episode under the navigator, or under ``policy`` (a
    ``LoadedPolicy`` of a quadruped run, deterministic) when one is given; ``paper_reward``
    scores it with App. D.2.4's reward (``route_reward`` and ``fall_cost`` 0)."""
    from envs_mjx import make
    from lmi.envelope import load_envelope

    if policy is None:
        env = make("quadruped")
        gain = jnp.asarray(load_envelope("quadruped").K, jnp.float32)
        act = lambda s: navigator_action(s, gain, env.params)  # noqa: E731
    else:
        if policy.config.task != "quadruped":
            raise ValueError(f"--run holds a {policy.config.task} run; expected a quadruped one")
        env = policy.env
        key = jax.random.PRNGKey(0)  # unused: the policy acts deterministically
        act = lambda s: policy.fn(policy.params, s.obs, s.safety_state, key, True)[0]  # noqa: E731
    params = env.params
    if paper_reward:
        params = params.replace(route_reward=0.0, fall_cost=0.0)

    def run(rng):
        state = env.reset(rng)

        def body(s, _):
            nxt = env.step(s, act(s), params)
            return nxt, (nxt.obs[0:2], nxt.info["phase"], nxt.violation, nxt.reward, nxt.done)

        _, out = jax.lax.scan(body, state, None, length=env.episode_length)
        return state.info["hfield"], out

    hfield, out = jax.jit(run)(jax.random.PRNGKey(seed))
    xy, phase, viol, reward = until_done(*(np.asarray(x) for x in out))
    heights = (np.asarray(hfield).reshape(HFIELD_NROW, HFIELD_NCOL) - 0.5) * HFIELD_ELEVATION
    return xy, phase, viol, reward, heights, params


def until_done(*series: np.ndarray) -> tuple[np.ndarray, ...]:
    """``series`` (T, ...) each, the last of them ``done`` (T,), cut after the first step that
    ended the episode (its time limit or a violation): a raw env keeps stepping a fallen robot,
    and its later rewards and violations belong to no episode. Returns the others, cut."""
    *kept, done = series
    ended = np.flatnonzero(done > 0.5)
    end = int(ended[0]) + 1 if ended.size else len(done)
    return tuple(x[:end] for x in kept)


def seconds(policy_steps: int, params) -> float:
    """The time ``policy_steps`` of the task's policy take (each ``action_repeat`` controller
    steps of ``dt``), in s."""
    return policy_steps * params.dt * params.action_repeat


def violation_text(viol: np.ndarray, params) -> str:
    """``"no violation"``, or the time at which the episode (``viol`` (T,) per policy step, cut
    at its end by ``until_done``) broke a constraint."""
    if not viol.any():
        return "no violation"
    step = int(np.argmax(viol > 0.5)) + 1
    return f"violated at {seconds(step, params):.2f} s"


def draw(episode, controller: str):
    """A matplotlib figure of ``episode`` (``rollout``'s tuple) titled with ``controller``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xy, phase, viol, reward, heights, params = episode
    extent = (
        HFIELD_CENTRE[0] - HFIELD_SIZE[0],
        HFIELD_CENTRE[0] + HFIELD_SIZE[0],
        HFIELD_CENTRE[1] - HFIELD_SIZE[1],
        HFIELD_CENTRE[1] + HFIELD_SIZE[1],
    )
    fig, ax = plt.subplots(figsize=(8, 5.5))
    im = ax.imshow(100 * heights, origin="lower", extent=extent, cmap="gray", alpha=0.8)
    fig.colorbar(im, ax=ax, label="terrain height (cm)")
    for k, colour in ((0, "tab:blue"), (1, "tab:orange"), (2, "tab:green")):
        sel = phase == k
        ax.plot(xy[sel, 0], xy[sel, 1], ".", ms=1.5, color=colour, label=f"phase {k}")
    for name, centre, colour in (("A", params.goal_a, "blue"), ("B", params.goal_b, "gold")):
        ax.add_patch(plt.Circle(centre, params.zone_radius, color=colour, alpha=0.5))
        ax.annotate(name, centre, ha="center", va="center", fontsize=14)
    ax.set(xlabel="x (m)", ylabel="y (m)", xlim=(-1.0, 4.5), ylim=(-2, 2), aspect="equal")
    ax.set_title(
        f"quadruped, {seconds(len(viol), params):.1f} s under {controller}:\n"
        f"{violation_text(viol, params)}, "
        f"final phase {int(phase[-1])}, return {reward.sum():.0f}"
    )
    ax.legend(loc="upper left")
    fig.tight_layout()
    return fig


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", default="docs/images/quadruped_delivery.png")
    p.add_argument("--seed", type=int, default=0, help="draws the terrain and the start")
    p.add_argument("--run", default=None, help="a quadruped run directory: walk its policy")
    p.add_argument("--seed-index", type=int, default=0, help="which of the run's seeds")
    p.add_argument("--paper-reward", action="store_true", help="score with App. D.2.4's reward")
    args = p.parse_args(argv)
    policy, controller = None, "K e + yaw navigator"
    if args.run is not None:
        from autosafe_jax.inference import load_policy

        policy = load_policy(args.run, args.seed_index)
        controller = f"{policy.config.method} (seed {policy.config.seed + args.seed_index})"
    episode = rollout(args.seed, policy, args.paper_reward)
    fig = draw(episode, controller)
    from autosafe_jax.storage import atomic_write

    atomic_write(Path(args.out), lambda f: fig.savefig(f, format="png", dpi=120))
    _, phase, viol, reward, _, params = episode
    print(
        f"saved {args.out}; final phase {int(phase[-1])}, {violation_text(viol, params)}, "
        f"return {reward.sum():.1f}"
    )


if __name__ == "__main__":
    main()
