"""Run configuration: per-env constants (REFERENCE §1–2), presets, and the split between static
structure (`TrainConfig`, a frozen dataclass) and sweepable hyperparameters (`HParams`, a pytree).

`preset="paper"` (default) follows the paper's text; `preset="official"` switches every field
where the reference code differs (docs/REFERENCE.md lists them) to the code's choice.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import types
import typing
from typing import Literal

import jax.numpy as jnp
import numpy as np
from flax import struct

from outpace_jax.potential import default_margin, default_reward_max


@dataclasses.dataclass(frozen=True)
class EnvConstants:
    """What the reference tunes per env (REFERENCE §1 table and §2)."""

    seed_steps: int
    bf_capacity: int  # B_f size in transitions
    lam: float  # Lipschitz penalty λ
    adam_eps: float  # SAC Adam ε
    L: float  # temporal-distance weight of the cost (paper table)
    max_dis: float  # largest start-to-goal distance (official cost scaling)
    pos_center: tuple[float, ...]  # input scaling (v − center) / width of goal-space coordinates
    pos_width: tuple[float, ...]
    pos_obs_index: tuple[int, ...]  # where the agent's position sits in the raw obs
    candidate_stride: int
    moved_threshold: float
    goal_noise: float  # curriculum goal = pool entry + N(0, goal_noise²)
    outcome_noise: float  # G+ = final goal + noise·(N(0,1) official | U(−1,1) paper)
    explore_radius: float  # post-success goals: ag + U(±explore_radius)
    f_target_noise: float
    cnml_input_scale: float
    cnml_first_step: int
    # Which goal coordinates the per-episode and post-success noise moves (1) or keeps (0),
    # and the box per-episode goals are clipped to (None: the env's goal bounds). The reference
    # keeps a push goal on the table: no z-noise, z clipped to [0.0147, 0.0148]; pick&place
    # goals are not clipped.
    noise_axes: tuple[float, ...] = ()  # empty: every coordinate
    goal_clip: tuple[tuple[float, ...], tuple[float, ...]] | None = None


_MAZE = dict(
    seed_steps=2000, lam=25.0, adam_eps=1e-2, L=0.02, pos_obs_index=(0, 1), candidate_stride=4,
    moved_threshold=0.2, goal_noise=0.5, outcome_noise=0.5, explore_radius=2.5,
    f_target_noise=0.1, cnml_input_scale=1.0, cnml_first_step=1000,
)
_SAWYER = dict(
    seed_steps=2000, bf_capacity=30_000, lam=25.0, adam_eps=1e-2, pos_center=(0.0, 0.0, 0.0),
    pos_width=(1.0, 1.0, 1.0), pos_obs_index=(), candidate_stride=4, moved_threshold=0.02,
    goal_noise=0.05, outcome_noise=0.05, explore_radius=0.1, f_target_noise=0.01,
    cnml_input_scale=1.0 / 0.05, cnml_first_step=1000,
)
ENV_CONSTANTS: dict[str, EnvConstants] = {
    "PointUMaze": EnvConstants(**_MAZE, bf_capacity=10_000, max_dis=8.1, pos_center=(4.0, 4.0),
                               pos_width=(6.0, 6.0)),
    "PointNMaze": EnvConstants(**_MAZE, bf_capacity=10_000, max_dis=18.0, pos_center=(4.0, 8.0),
                               pos_width=(6.0, 10.0)),
    "PointSpiralMaze": EnvConstants(**{**_MAZE, "lam": 50.0, "adam_eps": 1e-8},
                                    bf_capacity=20_000, max_dis=11.5, pos_center=(0.0, 0.0),
                                    pos_width=(10.0, 10.0)),
    "AntUMaze": EnvConstants(**{**_MAZE, "seed_steps": 4000, "adam_eps": 1e-8,
                                "candidate_stride": 6, "cnml_first_step": 2000},
                             bf_capacity=50_000, max_dis=8.1, pos_center=(4.0, 4.0),
                             pos_width=(6.0, 6.0)),
    "SawyerPegPush": EnvConstants(**_SAWYER, L=2.0, max_dis=0.79, noise_axes=(1.0, 1.0, 0.0),
                                  goal_clip=((-0.6, 0.2, 0.0147), (0.6, 1.0, 0.0148))),
    "SawyerPegPickPlace": EnvConstants(**_SAWYER, L=0.02, max_dis=0.81,
                                       goal_clip=((-math.inf,) * 3, (math.inf,) * 3)),
}


@struct.dataclass
class HParams:
    """Numeric hyperparameters a sweep may vary inside one program (all pytree leaves)."""

    sac_lr: jnp.ndarray
    sac_adam_eps: jnp.ndarray
    alpha_init: jnp.ndarray
    tau: jnp.ndarray
    gamma: jnp.ndarray
    f_lr: jnp.ndarray
    lam: jnp.ndarray
    lipschitz_bound: jnp.ndarray
    f_target_noise: jnp.ndarray
    cnml_lr: jnp.ndarray
    L: jnp.ndarray  # cost weight of the temporal-distance term
    guidance_c: jnp.ndarray
    goal_noise: jnp.ndarray
    reward_max: jnp.ndarray  # upper clip of the shaped reward (inf: none), any reward form
    reward_margin: jnp.ndarray  # the shaped reward's margin above its reference point
    critic_target_min: jnp.ndarray  # bounds of SAC's TD target (±inf: none)
    critic_target_max: jnp.ndarray
    f_adam_eps: jnp.ndarray  # f_φ's Adam ε: the env's SAC ε, as in the reference


SWEEPABLE = tuple(f.name for f in dataclasses.fields(HParams))


@functools.cache
def field_types(cls: type) -> types.MappingProxyType:
    """{field: type hint} of the dataclass `cls`, evaluated once: under `from __future__ import
    annotations` the hints are strings, and evaluating them costs more than building a config."""
    names = {f.name for f in dataclasses.fields(cls)}
    return types.MappingProxyType(
        {k: v for k, v in typing.get_type_hints(cls).items() if k in names})


@functools.cache
def literal_fields(cls: type) -> dict[str, tuple]:
    """{field: allowed values} for every dataclass field of `cls` typed `Literal[...]` or
    `Literal[...] | None` (None then allowed too), read from the type hints, so a new Literal
    field is validated without further code."""
    out = {}
    for name, hint in field_types(cls).items():
        args = (hint,)
        if typing.get_origin(hint) in (typing.Union, types.UnionType):
            args = typing.get_args(hint)
        allowed = tuple(v for a in args if typing.get_origin(a) is Literal
                        for v in typing.get_args(a))
        if allowed:
            out[name] = allowed + ((None,) if type(None) in args else ())
    return out


def check_literals(obj: object) -> None:
    """ValueError naming the field, its value and the allowed values for the first Literal
    field of the dataclass instance `obj` whose value is not one of them."""
    for name, allowed in literal_fields(type(obj)).items():
        value = getattr(obj, name)
        # `in` alone would accept 1 for True or 0.0 for 0; the allowed values are str/None
        if not any(value is a or (type(value) is type(a) and value == a) for a in allowed):
            raise ValueError(f"{name}={value!r}; choose one of {allowed}")


def _is(hint, value) -> bool:
    """Whether `value` has the type `hint` (int, float, bool, str, None, unions of them and
    tuple[X, ...]); Literal and any other hint count as matching (Literals: `check_literals`).
    numpy scalars count as their Python kinds; a bool is not an int or a float here."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return any(_is(a, value) for a in typing.get_args(hint))
    if hint is type(None):
        return value is None
    boolean = isinstance(value, (bool, np.bool_))
    if hint is bool:
        return boolean
    if hint is int:
        return isinstance(value, numbers.Integral) and not boolean
    if hint is float:
        return isinstance(value, numbers.Real) and not boolean
    if hint is str:
        return isinstance(value, str)
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return isinstance(value, tuple) and all(_is(args[0], v) for v in value)
    return True


def check_types(obj: object) -> None:
    """ValueError naming the field, its value and its type for the first field of the
    dataclass instance `obj` whose value is not of its annotated type (`_is`): e.g. a
    `--set num_envs=4.0` or `--set eval_with_collect=1` of the benchmarks, which take any
    Python literal."""
    for name, hint in field_types(type(obj)).items():
        value = getattr(obj, name)
        if not _is(hint, value):
            want = hint.__name__ if isinstance(hint, type) else str(hint).replace("typing.", "")
            raise ValueError(f"{name}={value!r} is not of type {want}")


# Hidden-layer widths: tuples, one int per layer.
WIDTH_FIELDS = ("sac_hidden", "f_hidden", "cnml_hidden", "vds_hidden",
                "goalgan_generator_hidden", "goalgan_discriminator_hidden")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything that shapes the program. `None` means "the env's or preset's default"
    (resolved by `resolve`)."""

    env: str = "PointUMaze"  # the env's registered name (envs_mjx.names())
    # KEY=VALUE overrides of the env's own config, e.g. ("preset=warp",): AntUMaze on MuJoCo Warp
    env_options: tuple[str, ...] = ()
    preset: Literal["paper", "official"] = "paper"  # the paper's text, or the reference code's
    seed: int = 0  # PRNG seed of the run (a sweep's members: their own seeds)
    total_env_steps: int = 500_000  # env steps of the run (per member in a sweep)
    # E parallel training episodes per round. A round collects E episodes, then makes its
    # SAC updates, so the policy is refreshed every E·T env steps; the reference collects one
    # episode at a time and updates after every env step. E = 1 is the closest (the policy
    # is one episode old at most); larger E trades that for throughput.
    num_envs: int = 1
    # The round's SAC updates inside its collect instead of after it: utd·E updates after
    # every env step of the E envs (after every 2nd where that is not a whole number of
    # actor periods), so the acting policy is at most 2 env steps old whatever E, as in the
    # reference's loop; the buffers are the round's start's (episodes enter them when they
    # end, as there). The evaluation inside the collect keeps the round's starting policy.
    interleave_updates: bool = False
    num_goals: int = 20  # K curriculum goals per proposal
    goal_every_rounds: int = 20  # rounds per proposal: every 20 episodes with E = 1
    seed_steps: int | None = None  # random-action env steps before SAC learns (None: env's)
    utd: float = 1.0  # SAC updates per env step
    batch_size: int = 512  # SAC minibatch
    sac_hidden: tuple[int, ...] = (512, 512, 512)  # SAC actor and critic hidden widths
    sac_dtype: Literal["float32", "bfloat16"] = "float32"  # SAC matmul dtype (params stay f32)
    # Remedies for a critic that bootstraps on its own overestimates, neither in the reference
    # (off in both presets): LayerNorm on the critics' hidden layers, and bounds on the TD
    # target, e.g. [r_min, r_max] / (1 − γ) of the reward form (also hyperparameters).
    critic_layer_norm: bool = False  # LayerNorm in SAC's critics
    critic_target_min: float = -math.inf  # lower bound of SAC's TD target (−inf: none)
    critic_target_max: float = math.inf  # upper bound of SAC's TD target (inf: none)
    # SAC's α: "sac" Adam on log α (paper), "clipped" the reference's fixed-step rule (None:
    # the preset's)
    temperature_rule: Literal["sac", "clipped"] | None = None
    # Every buffer is a FIFO of transitions (replay.py). B_f is a recent window of the main
    # buffer's data (10k transitions U/N, 20k Spiral, 50k Ant, 30k Sawyer); the post-success
    # buffer has B_f's capacity in the reference (None: that).
    buffer_capacity: int = 3_000_000  # main buffer, transitions
    post_capacity: int | None = None  # post-success buffer, transitions (None: B_f's)
    bf_capacity: int | None = None  # B_f, transitions (None: the env's)
    future_p: float = 0.8  # HER: share of goals relabelled from the episode's future
    post_frac: float = 0.2  # share of each SAC batch from the post-success buffer
    f_ensemble: int = 5  # f_φ ensemble members
    f_hidden: tuple[int, ...] = (64, 64)  # f_φ hidden widths
    f_activation: Literal["relu", "tanh"] | None = None  # f_φ's (None: the preset's)
    f_every: int = 1000  # env steps between f_φ blocks (at multiples ≥ seed_steps)
    f_first_step: int | None = None  # an extra first block (None: seed_steps // 2, reference)
    f_steps: int = 10  # f_φ updates per block
    f_batch: int = 512  # f_φ minibatch, from B_f
    # None: the curriculum's default, "potential" (f_φ-shaped) for OUTPACE and "sparse" for the
    # baselines, which learn no f_φ (the paper's baselines are SAC + HER on the sparse reward).
    reward: Literal["potential", "sparse"] | None = None
    # How f_φ shapes the reward; None: the preset's form ("scaled" paper, "official" official).
    reward_form: Literal["paper", "official", "scaled"] | None = None
    # Upper clip of the shaped reward, any form (inf: no clip; also the hyperparameter of the
    # same name, so a sweep can grid it). None: the form's default — 0.0 for the paper and
    # "scaled" forms, whose f(s′,g) − f(g,g) should peak at g, so positive values are fitting
    # errors (unclipped, a 120k-step CPU run had 30% positive rewards, up to +12, and its
    # critic diverged, Q mean +93); inf for the "official" form, unclipped in the reference.
    reward_max: float | None = None
    # Margin m added to the shaped reward's reference point, any form: a constant cost of
    # m / (2(σ + 0.1)) per step in the normalised forms (potential.py). Also the hyperparameter
    # of the same name. None: the form's own (potential.default_margin): 0.1 for "official"
    # (the reference's max + 0.1), 0.3 for "scaled" (without a cost per step of that size the
    # paper preset's agent does not learn to reach its goals), 0 for "paper".
    reward_margin: float | None = None
    cnml_hidden: tuple[int, ...] = (2048, 2048)  # meta-NML classifier hidden widths
    cnml_every: int = 3000  # env steps between meta-NML epochs (at multiples ≥ seed_steps)
    cnml_first_step: int | None = None  # env step of the first (cnml_first_epochs) epochs
    cnml_first_epochs: int = 3  # meta-NML epochs at cnml_first_step
    cnml_points: int = 512  # points per epoch → 2·points tasks
    cnml_outer_points: int = 1023  # per class in the outer set (REFERENCE §2: 1023 + the query)
    cnml_second_order: bool = True  # meta-NML's outer gradient through its inner step
    # Matmul precision of meta-NML's training and prediction: "default", the backend's (one
    # TF32 pass on recent NVIDIA GPUs, float32 on CPU); "highest", true float32, as the
    # reference's PyTorch computes (its matmuls do not use TF32 by default); or
    # "TF32_TF32_F32_X3" (GPU only), three TF32 passes, within 7.4e-6 of the PyTorch float32
    # loop in the prediction benchmark at a fraction of "highest"'s cost (docs/RESULTS.md); or
    # "BF16_BF16_F32", one bfloat16 pass with float32 accumulation, the cheapest on the GPU's
    # tensor cores and the least accurate (on an H100: the epoch 20% shorter, p up to 8.4e-3
    # from float32, docs/RESULTS.md; an option, not a default).
    cnml_precision: Literal["default", "highest", "TF32_TF32_F32_X3", "BF16_BF16_F32"] = "default"
    # Per class in the finetune context of each p_CNML call (reference: a fresh set of
    # 1,024 G+ samples with replacement and 1,024 main-buffer achieved goals per call, from
    # which each query and label draws its 63 points without replacement).
    cnml_context_points: int = 1024
    num_outcomes: int = 100  # |G+| examples
    # law of the noise on the G+ examples (None: the preset's)
    outcome_noise_law: Literal["uniform", "normal"] | None = None
    pool_trajectories: int = 100  # trajectories in the curriculum's candidate pool
    candidate_stride: int | None = None  # every n-th pool state a candidate (None: env's)
    # the curriculum cost's terms: both (Eq. 11), or one of them (the paper's ablations)
    cost: Literal["outpace", "only_cnml", "only_f"] = "outpace"
    # How the cost is formed ("objective": Eq. 10 with the guidance constant c). The
    # temporal-distance term v(s) is −f(ag₀, s) in the "official" form (reference, then min-max
    # scaled) and f(s, s) − f(ag₀, s) in "paper" / "objective": f is goal-conditioned, so each
    # candidate s has its own offset f(s, s), which the paper-form reward subtracts too;
    # unanchored, the cost would rank candidates by it.
    cost_form: Literal["paper", "objective", "official"] | None = None
    # Cap each candidate's temporal-distance term at that of the G+ example it is matched to
    # (an option of ours, off in both presets). Once p_CNML saturates near G+ (≈ 0.99 over a
    # 2-unit disc on PointNMaze), the −L·v term alone ranks the states there, and it prefers
    # the ones temporally *beyond* the desired outcomes: the N maze's goal sits 2.3 from a
    # dead-end corner, and every proposed goal ends up in that corner (docs/RESULTS.md). With
    # the cap a state gains nothing for lying farther from the start than its goal.
    cost_v_cap: bool = False
    matcher: Literal["auction", "sinkhorn", "hungarian", "scipy"] = "auction"  # Eq. 11's solver
    # Which curriculum proposes the goals (`outpace_jax.curricula`): OUTPACE (Alg. 1) or one of
    # the paper's baselines in the same trainer — "none" (SAC + HER on the final goal), "uniform"
    # (goals uniform on the free goal space), "hgg" (Ren et al. 2019), "currot" (Klink et al.
    # 2022), "vds" (value disagreement, Zhang et al. 2020), "alpgmm" (absolute learning
    # progress, Portelas et al. 2019), "goalgan" (goals of intermediate difficulty from a GAN,
    # Florensa et al. 2018), "plr" (prioritized level
    # replay, Jiang et al. 2021). docs/REFERENCE.md "Baseline curricula" has their constants and
    # simplifications.
    curriculum: Literal["outpace", "none", "uniform", "hgg", "currot", "vds",
                        "alpgmm", "goalgan", "plr"] = "outpace"
    # HGG's cost min_t ‖ag_t − g+‖ − V(s₀, ag_t)·max_dis·(1 − γ)/L + c·‖ag₀ − ag₀'‖: c = 3.0 and
    # L = 5.0 are the HGG paper's defaults (Ren et al. 2019, its code's --hgg_c, --hgg_L; the
    # OUTPACE reference config also has hgg_c 3.0); the V term is scaled as in the HGG code.
    hgg_c: float = 3.0  # HGG's weight c of the start-state distance
    hgg_L: float = 5.0  # HGG's L, the value term's divisor
    # CURROT (Klink et al. 2022): particles of the goal distribution, the performance threshold
    # δ (its maze experiment's DELTA = 0.8, there on the episode's success return, here on the
    # success rate), the per-update trust region ε in goal units (the farthest a particle moves;
    # None: √1.5 / 18 of the mean goal-box width: its maze bounds the squared W2 step by
    # METRIC_EPS 1.5 on an 18-unit context box; 0.816 on the U maze's 12 units) and the target
    # the particles are transported toward: "outcomes" (G+) or "uniform" (the free goal space,
    # CURROT's own maze target).
    currot_particles: int = 100  # CURROT: particles of the goal distribution
    currot_delta: float = 0.8  # CURROT: performance threshold δ (success rate)
    currot_epsilon: float | None = None  # CURROT: trust region ε, goal units (None: above)
    currot_target: Literal["outcomes", "uniform"] = "outcomes"  # CURROT: the target distribution
    # VDS (Zhang, Abbeel, Pinto 2020). The OUTPACE appendix runs it with the defaults of the CURROT
    # code (github.com/psclklnk/currot, its VDS teacher as the maze experiment sets it up: VDS_NQ 5,
    # VDS_LR 5e-4, the teacher's own defaults otherwise); the defaults here are CURROT's, the VDS
    # authors' code's values (github.com/zzyunzhi/vds, the `ve_run` entry point's defaults)
    # follow in brackets. CURROT's ensemble has no target network: its TD target is the ensemble
    # itself, without gradient, which τ = 1 after every update reproduces.
    vds_ensemble: int = 5  # VDS: Q-functions in the ensemble (CURROT's VDS_NQ) [3]
    vds_candidates: int = 1000  # VDS: candidate goals per draw (CURROT's n_samples) [1,000]
    vds_lr: float = 5e-4  # VDS: the ensemble's Adam learning rate (CURROT's VDS_LR) [1e-3]
    vds_tau: float = 1.0  # VDS: target-network step, 1 − polyak (CURROT has no target: 1) [0.05]
    # (the authors' target moves once per rollout cycle of 100 ensemble batches)
    vds_target_every: int = 1  # VDS: ensemble updates per target step (CURROT: every one) [100]
    vds_hidden: tuple[int, ...] = (128, 128, 128)  # VDS: member widths (CURROT's net_arch) [3×256]
    vds_activation: Literal["tanh", "relu"] = "tanh"  # VDS: member activation (net_arch) [relu]
    # (both the TD targets and the values whose std is the disagreement)
    vds_clip: bool = False  # VDS: clip values to [−1/(1 − γ), 0] (CURROT: no clip) [True]
    # (π at s′ in the TD target and at the starts; False: tanh μ, as DDPG's noiseless action)
    vds_sampled_action: bool = True  # VDS: SAC's sampled action (CURROT's get_action) [False]
    # (True: one δ over the N candidates for all K goals; False: goal k weighs the N at a start of
    # its own, as the authors' per-episode draw does)
    vds_start_per_candidate: bool = True  # VDS: a fresh start per candidate (CURROT) [False]
    # (False: uniform on the whole goal box, walls included, as CURROT's teacher draws its
    # contexts; True keeps every proposed goal in free space, as the other free-space samplers)
    vds_free_candidates: bool = True  # VDS: candidates (and the first goals) in free cells only
    # ALP-GMM (Portelas et al. 2019). The OUTPACE appendix runs it with the defaults of the CURROT
    # code (github.com/psclklnk/currot, its ALP-GMM teacher as the maze experiment sets it up for
    # SAC: AG_FIT_RATE 200, AG_P_RAND 0.2, AG_MAX_SIZE 500, the teacher's own defaults
    # otherwise); the defaults here are CURROT's, the authors' code's values (github.com/
    # flowersteam/teachDeepRL, its ALPGMM teacher's defaults) follow in brackets. Both codes fit
    # on the last fit_rate episodes after fit_rate episodes of uniform goals (nb_random), try
    # 2 … 10 components (potential_ks) and keep the best by AIC.
    alpgmm_fit_rate: int = 200  # ALP-GMM: episodes per fit and its window (AG_FIT_RATE) [250]
    alpgmm_bootstrap: int = 200  # ALP-GMM: uniform episodes before the first fit (nb_random) [250]
    alpgmm_max_components: int = 10  # ALP-GMM: mixtures of 2 … this many (potential_ks) [10]
    alpgmm_random_fraction: float = 0.2  # ALP-GMM: uniform share after it (AG_P_RAND) [0.2]
    alpgmm_history: int = 500  # ALP-GMM: episodes kept for ALP neighbours (AG_MAX_SIZE) [all]
    # ("return": the discounted sparse return on the episode's own goal, scaled by 1 − γ, as
    # CURROT's discounted return; "success": 0/1)
    alpgmm_competence: Literal["return", "success"] = "return"  # ALP-GMM: competence kind [return]
    # GoalGAN (Florensa et al. 2018). The OUTPACE appendix runs it with the defaults of the CURROT
    # code (github.com/psclklnk/currot, its GoalGAN teacher as the maze experiment sets it up for
    # SAC), which ports the paper's code (github.com/florensacc/rllab-curriculum); the defaults
    # here are CURROT's, the paper's code's values follow in brackets.
    goalgan_goid_low: float = 0.25  # GoalGAN: R_min, lowest success rate of a GOID goal [0.1]
    goalgan_goid_high: float = 0.75  # GoalGAN: R_max, highest success rate of a GOID goal [0.9]
    # GoalGAN: episodes per success-rate estimate; goals go out in num_goals // this groups,
    # each in this many slots (CURROT's maze n_rollouts 4) [n_traj 2 on its point maze, 3 ant]
    goalgan_rollouts: int = 4
    goalgan_old_fraction: float = 0.2  # GoalGAN: share of goals replayed from the buffer [1/3]
    # GoalGAN: std of the noise on generated and replayed goals, a fraction of the goal box's
    # width (CURROT's state_noise_level) [0.5 goal units on a 10-unit box]
    goalgan_noise: float = 0.1
    # GoalGAN: labelled goals per GAN training, the window it trains on (CURROT's update_size,
    # GG_FIT_RATE) [300: 200 new + 100 old goals labelled per outer iteration]
    goalgan_fit_rate: int = 200
    goalgan_gan_iters: int = 250  # GoalGAN: GAN iterations per training [250 on the ant maze]
    # GoalGAN: GAN iterations of the pretraining before the first proposal (CURROT's pretrain
    # default) [250, its gan_outer_iters]
    goalgan_pretrain_iters: int = 500
    # GoalGAN: what the pretraining fits: "uniform" free goals (CURROT: 1,000 uniform in the box)
    # or "start", achieved goals of random-action episodes from resets [the paper's smart_init]
    goalgan_pretrain: Literal["uniform", "start"] = "uniform"
    goalgan_noise_dim: int | None = None  # GoalGAN: generator noise size (None: goal size) [4]
    goalgan_generator_hidden: tuple[int, ...] = (256, 256)  # GoalGAN: generator widths (both)
    goalgan_discriminator_hidden: tuple[int, ...] = (128, 128)  # GoalGAN: discriminator widths
    goalgan_lr: float = 1e-3  # GoalGAN: RMSprop learning rate of both networks (both codes)
    # GoalGAN: capacity of the ring of old (mastered) goals; CURROT's buffer is unbounded
    goalgan_buffer: int = 1000
    # GoalGAN: a mastered goal enters the buffer only farther than this × the goal box's
    # diagonal from every buffered goal (CURROT's success_distance_threshold) [0.3 goal units]
    goalgan_spacing: float = 0.01
    # PLR (Jiang, Grefenstette, Rocktäschel 2021), goals as levels. The OUTPACE appendix runs it
    # with the defaults of the CURROT code (github.com/psclklnk/currot, its PLR teacher as the
    # maze experiment sets it up: PLR_BUFFER_SIZE 100, PLR_REPLAY_RATE 0.55, PLR_BETA 0.15,
    # PLR_RHO 0.45, values from the grid of its hyperparameter search, replay rate 0.55 / 0.7 /
    # 0.85 × β and ρ 0.15 / 0.3 / 0.45); the PLR authors' own example (github.com/
    # facebookresearch/level-replay, its README on Procgen) has β = 0.1, ρ = 0.1.
    plr_buffer_size: int = 100  # PLR: goals the level buffer holds
    plr_replay_rate: float = 0.55  # PLR: probability that a goal is replayed from the buffer
    plr_beta: float = 0.15  # PLR: temperature β of the rank prioritisation h = 1/rank
    plr_rho: float = 0.45  # PLR: weight ρ of the staleness distribution in the replay mix
    # PLR: λ of the score's GAE over the critic's one-step TD errors (the default of the PLR
    # authors' gae_lambda flag; 0 scores by the mean positive one-step TD error alone)
    plr_gae_lambda: float = 0.95
    explore_every: int = 10  # post-success goal switch period
    explore_candidates: int = 10  # post-success: candidate goals per switch
    explore_filter_step: int = 2048  # post-success: env step from which p_CNML ranks them
    eval_every: int = 10_000  # env steps between evaluations at the final goal
    eval_episodes: int = 10  # episodes per evaluation
    # Evaluate inside the next round's collect, in the same batch of env steps as its
    # training episodes (`trainer.Program.collect`), instead of in env steps of its own after
    # the round: the same policies are evaluated, at no extra env-step latency.
    eval_with_collect: bool = False
    # host side
    checkpoint_every: int = 100_000  # env steps between checkpoints (host side)
    run_dir: str | None = None  # where metrics, plots and checkpoints go (host side)

    def __post_init__(self):
        if self.env not in ENV_CONSTANTS:
            raise ValueError(f"env={self.env!r} unknown; known: {', '.join(ENV_CONSTANTS)}")
        check_literals(self)
        check_types(self)
        positive = ("total_env_steps", "num_envs", "num_goals", "goal_every_rounds",
                    "batch_size", "buffer_capacity", "f_ensemble", "f_every",
                    "f_steps", "f_batch", "cnml_every", "cnml_points", "cnml_outer_points",
                    "cnml_context_points",
                    "num_outcomes", "pool_trajectories", "explore_every",
                    "explore_candidates", "eval_every", "eval_episodes", "checkpoint_every",
                    "hgg_L", "currot_particles")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}={getattr(self, name)} must be positive")
        for name in WIDTH_FIELDS:  # tuples of ints by now (check_types)
            v = getattr(self, name)
            if not v or min(v) < 1:
                raise ValueError(f"{name}={v!r} must be a non-empty tuple of positive widths, "
                                 "e.g. (64, 64)")
        for name in ("seed_steps", "bf_capacity", "post_capacity", "candidate_stride",
                     "cnml_first_step", "f_first_step"):
            v = getattr(self, name)
            if v is not None and v < (1 if name == "candidate_stride" else 0):
                raise ValueError(f"{name}={v} must be non-negative")
        if self.utd < 0:
            raise ValueError(f"utd={self.utd} must be >= 0")
        if not self.critic_target_min < self.critic_target_max:  # also False for a NaN
            raise ValueError(f"critic_target_min={self.critic_target_min} must be below "
                             f"critic_target_max={self.critic_target_max}")
        if not 0.0 <= self.future_p <= 1.0:
            raise ValueError(f"future_p={self.future_p} must be in [0, 1]")
        if not 0.0 <= self.post_frac < 1.0:
            raise ValueError(f"post_frac={self.post_frac} must be in [0, 1)")
        if self.hgg_c < 0:
            raise ValueError(f"hgg_c={self.hgg_c} must be >= 0")
        if not 0.0 < self.currot_delta <= 1.0:
            raise ValueError(f"currot_delta={self.currot_delta} must be in (0, 1]")
        if self.currot_epsilon is not None and not self.currot_epsilon > 0:
            raise ValueError(f"currot_epsilon={self.currot_epsilon} must be positive")
        if self.vds_ensemble < 2:  # the disagreement is a std over the members
            raise ValueError(f"vds_ensemble={self.vds_ensemble} must be >= 2")
        for name in ("vds_candidates", "vds_target_every", "vds_lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)} must be positive")
        if not 0.0 < self.vds_tau <= 1.0:
            raise ValueError(f"vds_tau={self.vds_tau} must be in (0, 1]")
        if self.alpgmm_max_components < 2:  # the authors' smallest candidate has 2
            raise ValueError(f"alpgmm_max_components={self.alpgmm_max_components} must be >= 2")
        # a fit needs at least as many points as components, and its window lies in the ring
        if self.alpgmm_fit_rate < self.alpgmm_max_components:
            raise ValueError(f"alpgmm_fit_rate={self.alpgmm_fit_rate} must be >= "
                             f"alpgmm_max_components={self.alpgmm_max_components}")
        if self.alpgmm_bootstrap < self.alpgmm_max_components:
            raise ValueError(f"alpgmm_bootstrap={self.alpgmm_bootstrap} must be >= "
                             f"alpgmm_max_components={self.alpgmm_max_components}")
        if self.alpgmm_history < self.alpgmm_fit_rate:
            raise ValueError(f"alpgmm_history={self.alpgmm_history} must be >= "
                             f"alpgmm_fit_rate={self.alpgmm_fit_rate}")
        if not 0.0 <= self.alpgmm_random_fraction <= 1.0:
            raise ValueError(f"alpgmm_random_fraction={self.alpgmm_random_fraction} must be in "
                             "[0, 1]")
        if not 0.0 <= self.goalgan_goid_low <= self.goalgan_goid_high <= 1.0:
            raise ValueError(f"goalgan_goid_low={self.goalgan_goid_low} and goalgan_goid_high="
                             f"{self.goalgan_goid_high} must satisfy 0 <= low <= high <= 1")
        for name in ("goalgan_rollouts", "goalgan_fit_rate", "goalgan_gan_iters",
                     "goalgan_buffer", "goalgan_lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)} must be positive")
        for name in ("goalgan_pretrain_iters", "goalgan_noise", "goalgan_spacing"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 0")
        if not 0.0 <= self.goalgan_old_fraction <= 1.0:
            raise ValueError(f"goalgan_old_fraction={self.goalgan_old_fraction} must be in "
                             "[0, 1]")
        if self.goalgan_noise_dim is not None and self.goalgan_noise_dim < 1:
            raise ValueError(f"goalgan_noise_dim={self.goalgan_noise_dim} must be >= 1 or None")
        # each goal takes goalgan_rollouts of the K slots, so K must hold at least one group
        if self.curriculum == "goalgan" and self.num_goals < self.goalgan_rollouts:
            raise ValueError(f"num_goals={self.num_goals} must be >= goalgan_rollouts="
                             f"{self.goalgan_rollouts} for curriculum='goalgan'")
        if self.plr_buffer_size < 1:
            raise ValueError(f"plr_buffer_size={self.plr_buffer_size} must be positive")
        if not self.plr_beta > 0:  # h^{1/β}: β = 0 is the greedy limit, not a distribution
            raise ValueError(f"plr_beta={self.plr_beta} must be positive")
        for name in ("plr_replay_rate", "plr_rho", "plr_gae_lambda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}={getattr(self, name)} must be in [0, 1]")

    @property
    def constants(self) -> EnvConstants:
        return ENV_CONSTANTS[self.env]

    @property
    def official(self) -> bool:
        return self.preset == "official"


# The allowed values, read from TrainConfig's Literal types (the one place they are written).
PRESETS, COSTS, MATCHERS, CURRICULA = (literal_fields(TrainConfig)[k]
                                       for k in ("preset", "cost", "matcher", "curriculum"))
REWARDS = tuple(r for r in literal_fields(TrainConfig)["reward"] if r is not None)


def resolve(config: TrainConfig) -> TrainConfig:
    """Fill every `None` field from the env constants and the preset."""
    c = config.constants
    off = config.official
    fill = dict(
        seed_steps=c.seed_steps,
        cnml_first_step=c.cnml_first_step,
        bf_capacity=c.bf_capacity,
        post_capacity=config.bf_capacity or c.bf_capacity,
        candidate_stride=c.candidate_stride,
        temperature_rule="clipped" if off else "sac",
        f_activation="tanh" if off else "relu",
        # The paper's reward f(s′, g) − f(g, g) at the official statistics' scale: with the
        # paper's bound b = 1 the unscaled difference grows like the steps to the goal (tens
        # per step), which a γ = 0.99 critic regresses poorly; "paper" keeps it unscaled.
        reward_form="official" if off else "scaled",
        cost_form="official" if off else "paper",
        outcome_noise_law="normal" if off else "uniform",
    )
    if config.reward is None:
        from outpace_jax import curricula  # a curriculum says which reward it learns with

        fill["reward"] = ("potential" if curricula.get(config.curriculum).learns_potential
                          else "sparse")
    fill = {k: v for k, v in fill.items() if getattr(config, k) is None}
    config = dataclasses.replace(config, **fill)
    if config.f_first_step is None:
        config = dataclasses.replace(config, f_first_step=config.seed_steps // 2)
    if config.reward_max is None:
        config = dataclasses.replace(config, reward_max=default_reward_max(config.reward_form))
    if config.reward_margin is None:
        config = dataclasses.replace(config, reward_margin=default_margin(config.reward_form))
    return config


def default_hparams(config: TrainConfig) -> HParams:
    """The env's and preset's hyperparameters as float32 scalars (`config` resolved here, so an
    unresolved one works too)."""
    config = resolve(config)
    c = config.constants
    off = config.official
    vals = dict(
        sac_lr=1e-4, sac_adam_eps=c.adam_eps, alpha_init=0.3, tau=0.01, gamma=0.99,
        f_lr=1e-4, lam=c.lam, lipschitz_bound=0.1 if off else 1.0,
        f_target_noise=c.f_target_noise, cnml_lr=1e-3, L=c.L, guidance_c=4.0,
        goal_noise=c.goal_noise,
        reward_max=config.reward_max,
        reward_margin=config.reward_margin,
        critic_target_min=config.critic_target_min,
        critic_target_max=config.critic_target_max,
        f_adam_eps=c.adam_eps,
    )
    return HParams(**{k: jnp.asarray(v, jnp.float32) for k, v in vals.items()})


def cpu_demo(config: TrainConfig) -> TrainConfig:
    """The short CPU run of `make train`: small nets and budget, same algorithm."""
    return dataclasses.replace(
        config, total_env_steps=min(config.total_env_steps, 40_000),
        sac_hidden=(128, 128), cnml_hidden=(128, 128), batch_size=256, utd=0.25,
        cnml_points=128, cnml_outer_points=256, eval_every=10_000,
        buffer_capacity=200_000, num_envs=4, goal_every_rounds=5,
    )


def cpu_smoke(config: TrainConfig) -> TrainConfig:
    """`cpu_demo` nets with the fewest envs and the smallest buffers: a seconds-long smoke run
    of every piece (benchmarks' --quick, the batched-init regression test)."""
    return dataclasses.replace(cpu_demo(config), num_goals=4, pool_trajectories=8,
                               goal_every_rounds=1, buffer_capacity=20_000, bf_capacity=5_000)
