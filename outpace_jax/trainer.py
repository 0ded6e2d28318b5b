"""OUTPACE, paper Algorithm 1, as pure functions of a `TrainState`.

One training iteration is

    propose → collect → sac_updates → potential_block → cnml_epochs

(with `interleave_updates` the sac_updates run inside the collect, between its env steps);
each a pure, jittable function of the state (`Program` holds only static structure). The host
loop (`experiments/train.py`) decides *how many* updates of each kind a round gets from the
env-step schedule (REFERENCE §2: f_φ every 1000 steps, meta-NML every 3000, one SAC update per env
step × utd); those counts are static Python ints, identical across the members of a sweep, so
`jax.vmap` of every piece runs a whole sweep as one program per piece.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import envs_mjx
from outpace_jax import batching, cnml, curricula, curriculum, potential, replay, sac
from outpace_jax.config import HParams, TrainConfig, default_hparams, resolve

__all__ = ["MEMBER_LOOPS", "Program", "Runner", "Schedule", "TrainState", "over_members",
           "sac_updates_per_round", "schedule"]


@struct.dataclass
class TrainState:
    sac: sac.SACState
    potential: potential.PotentialState
    cnml: cnml.CNMLState
    main: replay.ReplayBuffer
    post: replay.ReplayBuffer
    bf: replay.ReplayBuffer
    pool: curriculum.TrajectoryPool
    outcomes: jax.Array  # G+ [n_outcomes, G]
    goals: jax.Array  # current curriculum goals [K, G]
    curriculum_state: object  # the curriculum's own pytree (`curricula`; () when it has none)
    hp: HParams
    rng: jax.Array
    env_steps: jax.Array  # int32
    cnml_epochs: jax.Array  # int32, meta-NML epochs done so far


@dataclasses.dataclass(frozen=True)
class Schedule:
    """What one round does (static ints)."""

    random_actions: bool
    propose: bool
    sac_updates: int
    f_steps: int
    cnml_epochs: int
    evaluate: bool  # evaluate the policy that ends the round, after it (`Program.evaluate`)
    # evaluate the policy that starts the round inside its collect (`eval_with_collect`)
    evaluate_in_collect: bool = False
    # make the round's sac_updates inside its collect (`interleave_updates`)
    sac_in_collect: bool = False


def make_env(config: TrainConfig) -> envs_mjx.GoalEnv:
    """The run's env: `config.env` with `config.env_options` (KEY=VALUE) applied."""
    return envs_mjx.make(config.env, **envs_mjx.base.parse_options(config.env_options))


@functools.cache
def horizon(config: TrainConfig) -> int:
    return make_env(config).horizon


def sac_updates_per_round(config: TrainConfig) -> int:
    """SAC updates of a round after the seed steps: utd × E·T, rounded."""
    config = resolve(config)
    return int(round(config.utd * config.num_envs * horizon(config)))


def interleave_chunk(updates: int, T: int, period: int) -> tuple[int, int]:
    """(c, k): a collect of T env steps that makes `updates` SAC updates inside makes k of
    them after every c env steps, c the fewest steps whose share is a whole number of the
    actor's `period` (SAC updates come in blocks of one period)."""
    if updates % T:
        raise ValueError(f"interleave_updates: {updates} SAC updates per round are not a whole "
                         f"number per env step of the {T}-step episodes (utd × num_envs must "
                         f"be an integer)")
    c = period // np.gcd(period, updates // T)
    if T % c:
        raise ValueError(f"interleave_updates: the {T}-step episodes do not split into "
                         f"chunks of {c} env steps of whole actor periods ({period})")
    return int(c), int(c * (updates // T))


def _multiples(every: int, lo: int, hi: int) -> int:
    """How many multiples of `every` lie in [lo, hi) (none where lo >= hi)."""
    return max(-(-hi // every) - (-(-lo // every)), 0)


def schedule(config: TrainConfig, round_index: int) -> Schedule:
    """The reference schedule in env steps, mapped onto rounds of E·T env steps."""
    config = resolve(config)
    per_round = config.num_envs * horizon(config)
    before, after = round_index * per_round, (round_index + 1) * per_round
    seeding = before < config.seed_steps

    def learning(every: int) -> int:
        """Multiples of `every` at or after the seed steps (reference: f_φ and meta-NML train
        on `step % every == 0` once the seed steps are over)."""
        return _multiples(every, max(before, config.seed_steps), after)

    def once(step: int) -> int:
        return int(before <= step < after)

    n_cnml = learning(config.cnml_every) + once(config.cnml_first_step) * config.cnml_first_epochs
    # What the curriculum does not use is not trained (f_φ still is for the shaped reward).
    cur = curricula.get(config.curriculum)
    train_f = cur.learns_potential or config.reward == "potential"
    return Schedule(
        random_actions=seeding,
        propose=(cur.proposes and round_index % config.goal_every_rounds == 0
                 and round_index > 0),
        sac_updates=0 if after <= config.seed_steps else sac_updates_per_round(config),
        f_steps=(learning(config.f_every) + once(config.f_first_step)) * config.f_steps * train_f,
        cnml_epochs=n_cnml * cur.learns_cnml,
        sac_in_collect=config.interleave_updates,
        **_evaluations(config, round_index, per_round),
    )


def _evaluations(config: TrainConfig, r: int, per_round: int) -> dict[str, bool]:
    """When round r evaluates. The policies evaluated are those at the ends of the rounds that
    hold a multiple of eval_every. Apart, each right after its round (`evaluate`); with
    `eval_with_collect`, inside the next round's collect, which starts from that same policy
    (`evaluate_in_collect`; round 0's collect also evaluates the initial policy), and the last
    round's own is left to the run's final evaluation."""
    def holds(i: int) -> bool:  # round i's steps [i·P, (i+1)·P) hold a multiple of eval_every
        return i >= 0 and _multiples(config.eval_every, i * per_round, (i + 1) * per_round) > 0

    if not config.eval_with_collect:
        return {"evaluate": holds(r), "evaluate_in_collect": False}
    return {"evaluate": False, "evaluate_in_collect": r == 0 or holds(r - 1)}


def _lift(v: np.ndarray, x: jax.Array) -> jax.Array:
    """v [D] shaped to broadcast against x [..., D] (the tests forbid implicit rank promotion)."""
    return jnp.reshape(v, (1,) * (x.ndim - 1) + (-1,))


# Dot algorithms that XLA's CPU backend cannot run as named: a ValueError at construction there.
_GPU_ONLY_PRECISIONS = {
    "TF32_TF32_F32_X3": "the CPU has no TF32 algorithm (its matmuls are float32 at 'default' "
                        "and 'highest' alike)",
    "BF16_BF16_F32": "the CPU computes it in float32, equal to 'highest', so the run would not "
                     "be in bfloat16",
}


class Program:
    """Static structure of a run: env, network shapes, buffer sizes. Methods are pure."""

    def __init__(self, config: TrainConfig):
        self.config = config = resolve(config)
        self.env = make_env(config)
        self.c = config.constants
        self.curriculum = curricula.get(config.curriculum)
        env = self.env
        if config.num_goals > config.pool_trajectories:
            raise ValueError(
                f"num_goals={config.num_goals} exceeds pool_trajectories="
                f"{config.pool_trajectories}: cannot match more goals than candidates"
            )
        self.T = env.horizon
        self.G = env.goal_size
        self.O = env.spec.obs_size
        self.A = env.action_size
        # Input scaling of the policy observation [obs, ag, g] (REFERENCE §2): goal-space
        # coordinates only; identity elsewhere.
        offset = np.zeros(env.observation_size, np.float32)
        width = np.ones(env.observation_size, np.float32)
        center = np.asarray(self.c.pos_center, np.float32)
        wide = np.asarray(self.c.pos_width, np.float32)
        for idx in (list(self.c.pos_obs_index), list(range(self.O, self.O + self.G)),
                    list(range(self.O + self.G, self.O + 2 * self.G))):
            if idx:
                offset[idx], width[idx] = center, wide
        self._obs_offset, self._obs_width = offset, width
        self._goal_center, self._goal_width = center, wide
        self.sac_config = sac.SACConfig(
            hidden=config.sac_hidden, temperature_rule=config.temperature_rule,
            compute_dtype=config.sac_dtype, critic_layer_norm=config.critic_layer_norm)
        self.f_config = potential.PotentialConfig(
            ensemble=config.f_ensemble, hidden=config.f_hidden,
            activation=config.f_activation, reward_form=config.reward_form)
        if config.cnml_precision in _GPU_ONLY_PRECISIONS and jax.default_backend() == "cpu":
            raise ValueError(f"cnml_precision={config.cnml_precision!r} needs a GPU; "
                             + _GPU_ONLY_PRECISIONS[config.cnml_precision])
        self.cnml_config = cnml.CNMLConfig(
            hidden=config.cnml_hidden, input_scale=self.c.cnml_input_scale,
            second_order=config.cnml_second_order, n_outer=config.cnml_outer_points,
            precision=None if config.cnml_precision == "default" else config.cnml_precision)
        self.candidate_stride = config.candidate_stride
        if config.interleave_updates:  # a clear error now rather than at the first round
            interleave_chunk(sac_updates_per_round(config), self.T, self.sac_config.period)
        self._noise_axes = np.asarray(self.c.noise_axes or (1.0,) * self.G, np.float32)
        clip = self.c.goal_clip or (env.spec.goal_low, env.spec.goal_high)
        self._goal_clip = tuple(np.asarray(b, np.float32) for b in clip)

    # ---- scaling ----------------------------------------------------------------------------
    def scale_obs(self, obs: jax.Array) -> jax.Array:
        """Policy observation [..., O+2G] → network input."""
        return (obs - _lift(self._obs_offset, obs)) / _lift(self._obs_width, obs)

    def scale_goal(self, g: jax.Array) -> jax.Array:
        return (g - _lift(self._goal_center, g)) / _lift(self._goal_width, g)

    def policy_obs(self, raw: jax.Array, ag: jax.Array, goal: jax.Array) -> jax.Array:
        return self.scale_obs(jnp.concatenate([raw, ag, goal], axis=-1))

    # ---- init -------------------------------------------------------------------------------
    def default_hparams(self) -> HParams:
        return default_hparams(self.config)

    def init(self, rng: jax.Array, hp: HParams) -> TrainState:
        cfg, env = self.config, self.env
        ks = jax.random.split(rng, 8)
        sac_hp = sac.SACHParams(lr=hp.sac_lr, adam_eps=hp.sac_adam_eps, gamma=hp.gamma,
                                tau=hp.tau, alpha_init=hp.alpha_init,
                                target_min=hp.critic_target_min,
                                target_max=hp.critic_target_max)
        # f_φ sees scaled goals, so the raw-space target noise (REFERENCE §2) is scaled too.
        f_hp = potential.PotentialHParams(
            lr=hp.f_lr, lam=hp.lam, bound=hp.lipschitz_bound,
            target_noise=hp.f_target_noise / float(np.mean(self._goal_width)),
            adam_eps=hp.f_adam_eps)
        buf = functools.partial(replay.init, obs_size=self.O, goal_size=self.G,
                                action_size=self.A)
        start = jax.vmap(env.reset)(jax.random.split(ks[4], cfg.num_goals))
        curriculum_state, goals = self.curriculum.init(self, ks[6], start.info["achieved_goal"])
        return TrainState(
            sac=sac.init(ks[0], self.sac_config, env.observation_size, self.A, sac_hp),
            potential=potential.init(ks[1], self.f_config, self.G, f_hp),
            cnml=cnml.init(ks[2], self.cnml_config, self.G).replace(meta_lr=hp.cnml_lr),
            main=buf(cfg.buffer_capacity), post=buf(cfg.post_capacity),
            bf=buf(cfg.bf_capacity),
            pool=curriculum.pool_init(cfg.pool_trajectories, self.T, self.G),
            outcomes=curriculum.outcome_examples(ks[3], env.final_goal, cfg.num_outcomes,
                                                 self.c.outcome_noise, cfg.outcome_noise_law),
            goals=goals,
            curriculum_state=curriculum_state,
            hp=hp,
            rng=ks[5],
            env_steps=jnp.zeros((), jnp.int32),
            cnml_epochs=jnp.zeros((), jnp.int32),
        )

    # ---- meta-NML helpers ---------------------------------------------------------------------
    def cnml_negatives(self, state: TrainState, rng: jax.Array, n: int) -> jax.Array:
        """meta-NML's n negatives [n, G], for training and for the inference context alike:
        achieved goals uniform over the main buffer (the reference's; a subclass may draw
        them otherwise, e.g. the curriculum probe's cell-balanced draw)."""
        return replay.sample_achieved(state.main, rng, n)

    def cnml_data(self, state: TrainState, rng: jax.Array) -> cnml.MetaNMLData:
        """Meta-NML data: G+ as positives, achieved goals of the main buffer as negatives."""
        neg = self.cnml_negatives(state, rng, self.config.cnml_outer_points)
        return cnml.MetaNMLData(pos=state.outcomes, neg=neg)

    def cnml_context(self, state: TrainState, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Finetune pool for CNML prediction, fresh per call as in the reference: n G+ samples
        with replacement (label 1) and n main-buffer achieved goals (label 0), n =
        cnml_context_points. Returns (x [2n, G], y [2n])."""
        n = self.config.cnml_context_points
        k_pos, k_neg = jax.random.split(rng)
        pos = state.outcomes[jax.random.randint(k_pos, (n,), 0, state.outcomes.shape[0])]
        neg = self.cnml_negatives(state, k_neg, n)
        x = jnp.concatenate([pos, neg], axis=0)
        y = jnp.concatenate([jnp.ones((n,), jnp.int32), jnp.zeros((n,), jnp.int32)])
        return x, y

    def p_cnml(self, state: TrainState, queries: jax.Array, rng: jax.Array) -> jax.Array:
        """p_CNML(e=1 | q) for queries [Q, G] → [Q]."""
        k1, k2 = jax.random.split(rng)
        context = self.cnml_context(state, k1)
        return cnml.predict(state.cnml.params, queries, context, k2, self.cnml_config)

    # ---- curriculum (Alg. 1 line 3) -----------------------------------------------------------
    def propose(self, state: TrainState) -> tuple[TrainState, dict]:
        """New curriculum goals in `state.goals`, by the configured curriculum (`curricula`)."""
        return self.curriculum.propose(self, state)

    # ---- rollouts (Alg. 1 lines 4–14) ---------------------------------------------------------
    def collect(self, state: TrainState, random_actions: bool, evaluate: bool = False,
                updates: int = 0) -> tuple[TrainState, dict]:
        """One round's E training episodes (Alg. 1 lines 4–14) into the buffers and the pool.

        evaluate (static): also run `evaluate`'s episodes of the policy the round starts from,
        in the same batch of env steps (E + eval_episodes envs): an evaluation then costs no
        env steps of its own, which matters where one env step's latency is what a round
        waits for (the Ant). Its metrics are `evaluate`'s, with eval/env_steps the env steps
        of that policy (the round's start, not its end).
        updates (static): SAC updates made inside the collect (`interleave_updates`): k of
        `sac_updates` after every c env steps (`interleave_chunk`), from the key
        fold_in(state.rng, 1), on the buffers of the round's start; the training episodes act
        with the policy of that moment, the evaluation's with the round's starting one. Its
        metrics are `sac_updates`' over all of them."""
        cfg, env = self.config, self.env
        E, T = cfg.num_envs, self.T
        rng, k_reset, k_goal, k_roll = jax.random.split(state.rng, 4)
        es = jax.vmap(env.reset)(jax.random.split(k_reset, E))
        ag0 = es.info["achieved_goal"]
        n_eval = cfg.eval_episodes if evaluate else 0
        if evaluate:  # the evaluation's episodes ride behind the training ones: rows E…
            # `evaluate`'s starts, drawn from a key of their own: the training episodes' keys,
            # and so their numbers, are those of a round without an evaluation.
            ev = jax.vmap(env.reset)(self._eval_keys(state))
        noise = state.hp.goal_noise * self._noise_axes
        if not self.curriculum.episode_noise:
            noise = 0.0 * noise
        goals = curriculum.episode_goals(k_goal, state.goals, E, noise,
                                         *self._goal_clip, ag0, env.success_radius)
        es = jax.vmap(env.with_goal)(es, goals)
        if evaluate:
            es = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), es, ev)
        use_p = (state.env_steps >= cfg.explore_filter_step) & (state.cnml_epochs > 0)
        ctx_key, k_roll = jax.random.split(k_roll)
        if self.curriculum.learns_cnml:
            # The pool's trace is shared by every exploration query of the rollout.
            context = cnml.prepare_context(state.cnml.params, self.cnml_context(state, ctx_key),
                                           self.cnml_config)

            def p_fn(q, key):
                return cnml.predict(state.cnml.params, q, context, key, self.cnml_config)
        else:  # meta-NML never trains (use_p stays False): uniform post-success goals
            def p_fn(q, key):
                return jnp.zeros(q.shape[:1], jnp.float32)

        start = state  # the round's start: what `evaluate` and a collect without updates act with

        def step(carry, xs, learner: sac.SACState):
            es, reached, since, first, hit = carry
            key, t = xs
            k_act, k_exp, k_p = jax.random.split(key, 3)
            raw = es.obs[:E, : self.O]
            ag = es.info["achieved_goal"][:E]
            goal = es.info["goal"][:E]
            if random_actions:
                a = jax.random.uniform(k_act, (E, self.A), minval=env.action_low[None],
                                       maxval=env.action_high[None])
            else:
                a = sac.act(learner, self.scale_obs(es.obs[:E]), k_act, False)
            if evaluate:  # `evaluate`'s deterministic actions, of the round's starting policy
                a = jnp.concatenate([a, sac.act(start.sac, self.scale_obs(es.obs[E:]), k_act,
                                                True)])
            nxt = jax.vmap(env.step)(es, a)
            hit = hit | (nxt.info["success"][E:] > 0)
            succ = nxt.info["success"][:E] > 0
            first = jnp.where(succ & ~reached & (first < 0), t, first)
            # A NaN-recovery reset inside the episode (the Ant's guard) is a jump that no
            # transition may bridge: the buffers and the pool read a trajectory as continuous.
            jumped = (nxt.metrics["nan_physics"][:E] > es.metrics["nan_physics"][:E]
                      if "nan_physics" in es.metrics else jnp.zeros((E,), bool))
            reached = reached | succ
            since = since + 1
            switch = reached & (succ | (since >= cfg.explore_every))

            def new_goals():
                return curriculum.explore_goals(
                    k_exp, nxt.info["achieved_goal"][:E], lambda q: p_fn(q, k_p),
                    self.c.explore_radius * self._noise_axes, cfg.explore_candidates, env.goal_low,
                    env.goal_high, use_p)

            # Lazy under the sweep's member vmap: p is asked for only when a member switches.
            fresh = batching.cond_any(jnp.any(switch), new_goals,
                                      lambda: nxt.info["goal"][:E])
            new_goal = jnp.where(switch[:, None], fresh, nxt.info["goal"][:E])
            if evaluate:  # the evaluation's episodes keep the final goal
                new_goal = jnp.concatenate([new_goal, nxt.info["goal"][E:]])
            nxt = jax.vmap(env.with_goal)(nxt, new_goal)
            since = jnp.where(switch, 0, since)
            rec = (raw, ag, goal, a[:E], jumped)
            return (nxt, reached, since, first, hit), rec

        init = (es, jnp.zeros((E,), bool), jnp.zeros((E,), jnp.int32),
                jnp.full((E,), -1, jnp.int32), jnp.zeros((n_eval,), bool))
        xs = (jax.random.split(k_roll, T), jnp.arange(T, dtype=jnp.int32))
        sac_metrics = {}
        if not updates:
            carry, recs = jax.lax.scan(lambda c, x: step(c, x, start.sac), init, xs)
        else:
            c, k = interleave_chunk(updates, T, self.sac_config.period)

            def chunk(carry, xs):  # c env steps, then k SAC updates
                inner, st = carry
                recs = []
                for i in range(c):
                    inner, rec = step(inner, jax.tree.map(lambda x: x[i], xs), st.sac)
                    recs.append(rec)
                st, m, cm = self._sac_blocks(st, k)
                return (inner, st), (jax.tree.map(lambda *r: jnp.stack(r), *recs), (m, cm))

            # From here `state` holds the learner after the round's updates; `start` the one
            # the round began with (what the evaluation's episodes acted with).
            (carry, state), (recs, (m, cm)) = jax.lax.scan(
                chunk, (init, state.replace(rng=jax.random.fold_in(state.rng, 1))),
                jax.tree.map(lambda x: x.reshape(T // c, c, *x.shape[1:]), xs))
            recs = jax.tree.map(lambda x: x.reshape(T, *x.shape[2:]), recs)
            sac_metrics = self._sac_summary(state.hp.gamma, m, cm)
        (es, reached, _, first, hit), (raw, ag, goal, act, jumped) = carry, recs
        eval_metrics = {}
        if evaluate:
            eval_metrics = self._eval_metrics(start, hit, es.info["achieved_goal"][E:])
            es = jax.tree.map(lambda x: x[:E], es)
        # [T, E, ...] → [E, T, ...], final state appended to obs and ag.
        raw = jnp.concatenate([raw, es.obs[None, :, : self.O]], axis=0).swapaxes(0, 1)
        ag = jnp.concatenate([ag, es.info["achieved_goal"][None]], axis=0).swapaxes(0, 1)
        goal, act = goal.swapaxes(0, 1), act.swapaxes(0, 1)
        split = jnp.where(first >= 0, first + 1, T)  # main: [0, split), post: [split, T)
        # Transitions from the first jump on are dropped (see `jumped` above).
        jumped = jumped.swapaxes(0, 1)
        cut = jnp.where(jnp.any(jumped, axis=1), jnp.argmax(jumped, axis=1), T).astype(jnp.int32)
        zeros = jnp.zeros((E,), jnp.int32)
        main_end = jnp.minimum(split, cut)
        if self.curriculum.observes:
            state = self.curriculum.observe(self, state, curricula.Episodes(
                goal=goals, success=reached, obs=raw, ag=ag,
                slot=curriculum.pool_slots(state.pool, ag, self.c.moved_threshold,
                                           keep=cut == T), steps=main_end))
        state = state.replace(
            main=replay.add_episodes(state.main, raw, ag, goal, act, zeros, main_end),
            post=replay.add_episodes(state.post, raw, ag, goal, act, split,
                                     jnp.maximum(split, cut)),
            bf=replay.add_episodes(state.bf, raw, ag, goal, act, zeros, main_end),
            pool=curriculum.pool_add(state.pool, ag, self.c.moved_threshold,
                                     keep=cut == T),
            env_steps=state.env_steps + E * T,
            rng=rng,
        )
        final = self.env.final_goal[None]
        goal_to_final = jnp.linalg.norm(state.goals - final, axis=-1)  # [K]
        metrics = {
            "train/curriculum_success": jnp.mean(reached.astype(jnp.float32)),
            "train/goal_to_final": jnp.mean(goal_to_final),
            # The mean above is over K goals from K distinct trajectories (each is used once):
            # the nearest goal and the share of episodes that passed through the final goal's
            # success ball tell "the pool has not got there" from "few trajectories have".
            "train/goal_to_final_min": jnp.min(goal_to_final),
            "train/touched_final": jnp.mean(jnp.any(jnp.linalg.norm(ag - final[:, None], axis=-1)
                                                    <= self.env.success_radius, axis=1)),
            "train/goal_from_start": jnp.mean(jnp.linalg.norm(
                state.goals - jnp.mean(ag0, axis=0, keepdims=True), axis=-1)),
            "train/final_dist": jnp.mean(jnp.linalg.norm(ag[:, -1] - final, axis=-1)),
            "train/nan_actions": jnp.sum(es.metrics["nan_actions"]),
            "train/cut_episodes": jnp.sum((cut < T).astype(jnp.float32)),
            **eval_metrics,
            **sac_metrics,
        }
        return state, metrics

    # ---- learning (Alg. 1 lines 16–21) --------------------------------------------------------
    def rewards(self, state: TrainState, success: jax.Array, next_ag: jax.Array,
                goal: jax.Array) -> jax.Array:
        """SAC's reward [...] of transitions with success [...] (bool or 0/1), next_ag and
        goal [..., G] raw: what a curriculum scoring the critic's errors must use too."""
        if self.config.reward == "sparse":
            return success.astype(jnp.float32) - 1.0
        r = potential.reward(state.potential, self.scale_goal(next_ag), self.scale_goal(goal),
                             state.hp.reward_margin)
        return jnp.minimum(r, state.hp.reward_max)

    def sac_updates(self, state: TrainState, n: int) -> tuple[TrainState, dict]:
        """n SAC updates (rounded up to the actor/target period), each on a fresh mixed
        main/post-success batch with f_φ-shaped (or sparse) rewards; a curriculum that
        `learns_values` learns from each block's batches right after SAC's update."""
        state, metrics, cmetrics = self._sac_blocks(state, n)
        return state, self._sac_summary(state.hp.gamma, metrics, cmetrics)

    def _sac_blocks(self, state: TrainState, n: int) -> tuple[TrainState, dict, dict]:
        """`sac_updates` with its metrics per block of one period, unreduced [blocks]."""
        cfg = self.config
        period = self.sac_config.period
        n_post = int(round(cfg.post_frac * cfg.batch_size))

        def batch(st, key):
            s = replay.sample_mixed(st.main, st.post, key, cfg.batch_size, frac_b=cfg.post_frac,
                                    future_p=cfg.future_p, success_radius=self.env.success_radius)
            t = sac.Transition(
                obs=self.policy_obs(s.obs, s.ag, s.goal),
                action=s.action,
                reward=self.rewards(st, s.success, s.next_ag, s.goal),
                next_obs=self.policy_obs(s.next_obs, s.next_ag, s.goal),
                done=s.success.astype(jnp.float32),
            )
            return t, s.relabelled, st.post.size >= n_post

        def frac(mask, where):
            return jnp.sum(mask & where) / jnp.maximum(jnp.sum(where), 1)

        def body(st, key):
            k1, k2 = jax.random.split(key)
            batches, relabelled, post_used = jax.vmap(lambda k: batch(st, k))(
                jax.random.split(k1, period))
            new_sac, m = sac.update_block(st.sac, batches, k2)
            st = st.replace(sac=new_sac)
            cm = {}
            if self.curriculum.learns_values:  # its own learner, on the batches SAC just used
                st, cm = self.curriculum.learn(self, st, batches, jax.random.fold_in(key, 1))
            # What tells a critic that diverges on its own (Q far outside the band of returns
            # the seen rewards allow, below) from one fed positive rewards, and where those come
            # from: the main or post-success rows, relabelled goals or stored ones.
            r = batches.reward
            pos = r > 0
            row = jnp.arange(cfg.batch_size)[None, :]
            post_rows = (row >= cfg.batch_size - n_post) & post_used[:, None]
            m = {**m, "reward_mean": jnp.mean(r), "reward_max": jnp.max(r),
                 "reward_min": jnp.min(r), "pos_main": frac(pos, ~post_rows),
                 "pos_post": frac(pos, post_rows), "pos_relabelled": frac(pos, relabelled),
                 "pos_stored": frac(pos, ~relabelled)}
            return st, (m, cm)

        rng, key = jax.random.split(state.rng)
        steps = -(-n // period)
        state, (metrics, cmetrics) = jax.lax.scan(body, state.replace(rng=rng),
                                                  jax.random.split(key, steps))
        return state, metrics, cmetrics

    @staticmethod
    def _sac_summary(gamma: jax.Array, metrics: dict, cmetrics: dict) -> dict:
        """The SAC (and curriculum learner) metrics of `_sac_blocks` calls [..., blocks]:
        means over every block, the rewards' extremes and the band of returns they allow."""
        out = {f"sac/{k}": jnp.mean(v) for k, v in metrics.items()}
        out.update({k: jnp.mean(v) for k, v in cmetrics.items()})
        out["sac/reward_max"] = jnp.max(metrics["reward_max"])
        out["sac/reward_min"] = jnp.min(metrics["reward_min"])
        out["sac/q_band_low"], out["sac/q_band_high"] = sac.return_band(
            out["sac/reward_min"], out["sac/reward_max"], gamma)
        return out

    def potential_block(self, state: TrainState, n: int) -> tuple[TrainState, dict]:
        """n f_φ steps on B_f, then the reward statistics from what those steps saw: f on each
        step's target and policy states (n × 2 × f_batch values, as the reference)."""
        cfg = self.config

        def body(carry, key):
            st = carry
            k1, k2 = jax.random.split(key)
            s = replay.sample(st.bf, k1, cfg.f_batch, future_p=cfg.future_p,
                              success_radius=self.env.success_radius)
            batch = potential.Batch(ag=self.scale_goal(s.ag), next_ag=self.scale_goal(s.next_ag),
                                    goal=self.scale_goal(s.goal))
            new_f, m = potential.train_step(st.potential, batch, k2)
            return st.replace(potential=new_f), (m, potential.batch_values(new_f, batch, k2))

        rng, key = jax.random.split(state.rng)
        state, (metrics, values) = jax.lax.scan(body, state.replace(rng=rng),
                                                jax.random.split(key, n))
        f = potential.refresh_stats(state.potential, values)
        out = {f"f/{k}": jnp.mean(v) for k, v in metrics.items()}
        out.update({"f/stat_max": f.stat_max, "f/stat_std": f.stat_std})
        return state.replace(potential=f), out

    def cnml_train(self, state: TrainState, epochs: int = 1) -> tuple[TrainState, dict]:
        def body(carry, key):
            st = carry
            k1, k2 = jax.random.split(key)
            new, m = cnml.meta_train_epoch(st.cnml, self.cnml_data(st, k1), k2,
                                           self.cnml_config, self.config.cnml_points)
            return st.replace(cnml=new), m

        rng, key = jax.random.split(state.rng)
        state, metrics = jax.lax.scan(body, state.replace(rng=rng), jax.random.split(key, epochs))
        state = state.replace(cnml_epochs=state.cnml_epochs + epochs)
        return state, jax.tree.map(jnp.mean, metrics)

    # ---- evaluation -------------------------------------------------------------------------
    def evaluate(self, state: TrainState) -> dict:
        """eval/success_rate over eval_episodes deterministic episodes on the final goal
        (an episode counts as a success at its first success, as if it ended there)."""
        env = self.env
        keys = self._eval_keys(state)
        es = jax.vmap(env.reset)(keys)

        def step(carry, _):
            es, hit = carry
            a = sac.act(state.sac, self.scale_obs(es.obs), keys[0], True)
            es = jax.vmap(env.step)(es, a)
            return (es, hit | (es.info["success"] > 0)), None

        (es, hit), _ = jax.lax.scan(step, (es, jnp.zeros((keys.shape[0],), bool)), None,
                                    length=self.T)
        return self._eval_metrics(state, hit, es.info["achieved_goal"])

    def _eval_keys(self, state: TrainState) -> jax.Array:
        """The evaluation episodes' reset keys [eval_episodes]: a function of the state's key
        alone, so that an evaluation inside a collect starts the episodes `evaluate` of the
        previous round's end would, unless a proposal drew from the key in between."""
        return jax.random.split(jax.random.fold_in(state.rng, 7), self.config.eval_episodes)

    def _eval_metrics(self, state: TrainState, hit: jax.Array, ag_end: jax.Array) -> dict:
        """Evaluation metrics from the episodes' successes hit [n] and last achieved goals
        [n, G]; eval/env_steps: the env steps of the evaluated policy (`state`'s)."""
        final = self.env.final_goal[None]
        return {
            "eval/success_rate": jnp.mean(hit.astype(jnp.float32)),
            "eval/final_dist": jnp.mean(jnp.linalg.norm(ag_end - final, axis=-1)),
            "eval/goal_to_final": jnp.mean(jnp.linalg.norm(state.goals - final, axis=-1)),
            "eval/env_steps": state.env_steps.astype(jnp.float32),
        }

    # ---- one iteration ----------------------------------------------------------------------
    def train_round(self, state: TrainState, plan: Schedule) -> tuple[TrainState, dict]:
        """Alg. 1, one iteration: propose → collect → SAC → f_φ → meta-NML (and eval)."""
        return _round(state, plan, self.propose, self.collect, self.sac_updates,
                      self.potential_block, self.cnml_train, self.evaluate)


def _round(state, plan: Schedule, propose, collect, sac_updates, potential_block, cnml_epoch,
           evaluate) -> tuple[TrainState, dict]:
    """The order of one iteration, shared by `Program` (pure) and `Runner` (jitted pieces)."""
    metrics = {}
    if plan.propose:
        state, m = propose(state)
        metrics.update(m)
    state, m = collect(state, plan.random_actions, plan.evaluate_in_collect,
                       plan.sac_updates if plan.sac_in_collect else 0)
    metrics.update(m)
    if plan.sac_updates and not plan.sac_in_collect:
        state, m = sac_updates(state, plan.sac_updates)
        metrics.update(m)
    if plan.f_steps:
        state, m = potential_block(state, plan.f_steps)
        metrics.update(m)
    for _ in range(plan.cnml_epochs):  # one epoch per call: one compiled program for any count
        state, m = cnml_epoch(state)
        metrics.update(m)
    if plan.evaluate:
        metrics.update(evaluate(state))
    return state, metrics


MEMBER_LOOPS = ("vmap", "map")


def over_members(f: Callable, how: str = "vmap",
                 sharding: jax.sharding.NamedSharding | None = None) -> Callable:
    """f over a leading member axis of every argument and result.

    "vmap": one batched program (fast on an accelerator; a member equals its seed alone to
    float32 rounding, since XLA orders batched reductions differently). "map": `lax.map`, the
    members one after another inside the program, each through the unbatched computation — on
    CPU a member then equals its seed alone bit for bit, provided LLVM emits no fused
    multiply-adds, whose contraction depends on the surrounding fusion
    (`XLA_FLAGS=--xla_cpu_max_isa=AVX`; measured: every leaf equal over 3 rounds with it,
    last-bit differences in SAC's Adam moments without). With a sharding, "map" runs under
    `shard_map`, each device looping over its own members; sharding then changes no bit either
    once XLA's common-subexpression elimination is off as well (`--xla_disable_hlo_passes=cse`:
    compiled for several devices, CSE merges other expressions; tests/test_sweep_bitwise.py)."""
    if how not in MEMBER_LOOPS:
        raise ValueError(f"member loop {how!r} not in {MEMBER_LOOPS}")
    if how == "vmap":
        return jax.vmap(f)

    def mapped(*args):
        return jax.lax.map(lambda xs: f(*xs), args)

    if sharding is None:
        return mapped
    # check_vma off: the pieces' own scans start from constants (zeros carries) that the
    # checker would want marked device-varying; every value here is per member anyway.
    return jax.shard_map(mapped, mesh=sharding.mesh, in_specs=sharding.spec,
                         out_specs=sharding.spec, check_vma=False)


class Runner:
    """The jit boundary: each piece of `Program` jitted once (and mapped over a leading sweep
    axis when `batched`, see `over_members`), called in `train_round` order. Counts in a
    `Schedule` are static, so a run compiles one program per piece, whatever the schedule."""

    def __init__(self, program: Program, batched: bool = False,
                 sharding: jax.sharding.NamedSharding | None = None, members: str = "vmap"):
        """sharding: where `init` puts every leaf of a batched state (e.g. the member axis
        split over devices). Without it XLA replicates the leaves that do not depend on the
        inputs — the replay buffers, most parameters — on every device.
        members: how a batched runner loops over members, "vmap" | "map" (`over_members`)."""
        self.program = program
        wrap = (functools.partial(over_members, how=members, sharding=sharding) if batched
                else (lambda f: f))
        p = program
        # A piece's state goes back where it came from. Left to XLA, the outputs on a
        # one-device mesh come back labelled replicated (the same bytes, another sharding), so
        # a piece first called after round 0 lowered to another program text than one
        # compiled up front from the initial state: another persistent-cache key.
        # (Metrics: XLA's choice.)
        kept = {} if sharding is None else {"out_shardings": (sharding, None)}

        def piece(f: Callable) -> Callable:  # state -> (state, metrics), the state donated
            return jax.jit(wrap(f), donate_argnums=0, **kept)

        self._propose = piece(p.propose)
        self._collect = functools.lru_cache(maxsize=None)(
            lambda flag, ev, n: piece(functools.partial(
                p.collect, random_actions=flag, evaluate=ev, updates=n)))
        self._sac = functools.lru_cache(maxsize=None)(
            lambda n: piece(functools.partial(p.sac_updates, n=n)))
        self._f = functools.lru_cache(maxsize=None)(
            lambda n: piece(functools.partial(p.potential_block, n=n)))
        self._cnml = piece(functools.partial(p.cnml_train, epochs=1))
        self._eval = jax.jit(wrap(p.evaluate))
        # Committed to a device, like the leaves of a restored checkpoint (orbax commits
        # them): a fresh and a resumed state then run the same compiled pieces.
        placement = sharding or jax.sharding.SingleDeviceSharding(jax.devices()[0])
        self.init = jax.jit(wrap(p.init), out_shardings=placement)

    def train_round(self, state: TrainState, plan: Schedule) -> tuple[TrainState, dict]:
        return _round(state, plan, self._propose, lambda s, r, ev, n: self._collect(r, ev, n)(s),
                      lambda s, n: self._sac(n)(s), lambda s, n: self._f(n)(s), self._cnml,
                      self._eval)

    def evaluate(self, state: TrainState) -> dict:
        return self._eval(state)

    def precompile(self, state: TrainState, plans: Iterable[Schedule],
                   evaluate: bool = False, threads: int = 1) -> int:
        """Compile every piece that rounds of these `plans` call (and, with `evaluate`, the
        standalone evaluation), each once, before the first round; returns how many programs.

        The pieces are traced and lowered here one after another (Python), then XLA compiles
        them, `threads` at a time: where cores are idle a fresh machine then waits for its
        longest compilation rather than their sum. (Compiling as the rounds go, a piece first
        called compiles while the rounds queued before it run, which hides part of it.) The
        compiled programs land in jax's caches, so the rounds' own calls of the pieces compile
        nothing. In jax's persistent cache they share their keys with a run that compiles as
        it goes, but for one: the policy's collect, in which jax emits a small helper function
        once or twice depending on what the process traced before it (docs/RESULTS.md,
        "Compiled programs carried to a fresh machine"). `state` gives the shapes and
        placements (a fresh or restored state; nothing is run or donated)."""
        if threads < 1:
            raise ValueError(f"precompile: threads={threads} must be >= 1")
        # `_round` decides which pieces a plan calls; these stand-ins note them instead (the
        # cached jitted pieces are one object per program, so a dict keyed by them dedups).
        wanted: dict[Callable, None] = {self._eval: None} if evaluate else {}

        def note(fn: Callable, s: TrainState) -> tuple[TrainState, dict]:
            wanted[fn] = None
            return s, {}

        for plan in plans:
            _round(state, plan, lambda s: note(self._propose, s),
                   lambda s, r, ev, n: note(self._collect(r, ev, n), s),
                   lambda s, n: note(self._sac(n), s), lambda s, n: note(self._f(n), s),
                   lambda s: note(self._cnml, s), lambda s: note(self._eval, s)[1])
        lowered = [fn.lower(state) for fn in wanted]
        if lowered:
            with ThreadPoolExecutor(min(threads, len(lowered))) as pool:
                list(pool.map(lambda low: low.compile(), lowered))
        return len(lowered)

    def pieces(self, sac_updates: int, f_steps: int) -> dict[str, Callable]:
        """The jitted pieces of a round by name, each state -> (state, metrics) with the state
        donated: what a benchmark or a profiler times one at a time. With
        `interleave_updates` the collects make the `sac_updates` inside."""
        inside = sac_updates if self.program.config.interleave_updates else 0
        return {"propose": self._propose, "collect_random": self._collect(True, False, 0),
                "collect": self._collect(False, False, inside),
                "collect_evaluate": self._collect(False, True, inside),
                "sac": self._sac(sac_updates),
                "f_phi": self._f(f_steps), "cnml_epoch": self._cnml,
                "evaluate": lambda s: (s, self._eval(s))}
