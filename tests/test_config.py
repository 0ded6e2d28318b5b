"""TrainConfig validation: every Literal field, resolution, and the one table of env constants."""

import dataclasses
import math
import re
from typing import Literal

import numpy as np
import pytest

from outpace_jax import config as cfg
from outpace_jax import sac
from outpace_jax.config import WIDTH_FIELDS, TrainConfig

# Written out by hand, so a type-hint reader that misses a field (or a `| None`) fails here.
EXPECTED_LITERALS = {
    "preset": ("paper", "official"),
    "sac_dtype": ("float32", "bfloat16"),
    "cnml_precision": ("default", "highest", "TF32_TF32_F32_X3", "BF16_BF16_F32"),
    "temperature_rule": ("sac", "clipped", None),
    "f_activation": ("relu", "tanh", None),
    "reward": ("potential", "sparse", None),
    "reward_form": ("paper", "official", "scaled", None),
    "outcome_noise_law": ("uniform", "normal", None),
    "cost": ("outpace", "only_cnml", "only_f"),
    "cost_form": ("paper", "objective", "official", None),
    "matcher": ("auction", "sinkhorn", "hungarian", "scipy"),
    "curriculum": ("outpace", "none", "uniform", "hgg", "currot", "vds", "alpgmm", "goalgan",
                   "plr"),
    "currot_target": ("outcomes", "uniform"),
    "vds_activation": ("tanh", "relu"),
    "alpgmm_competence": ("return", "success"),
    "goalgan_pretrain": ("uniform", "start"),
}


def test_literal_fields_read_from_the_hints():
    assert cfg.literal_fields(TrainConfig) == EXPECTED_LITERALS


@pytest.mark.parametrize("field", sorted(EXPECTED_LITERALS))
def test_every_literal_field_validated_at_construction(field):
    allowed = EXPECTED_LITERALS[field]
    for v in allowed:
        assert getattr(TrainConfig(**{field: v}), field) == v
    for bad in ("no-such-value", allowed[0].upper(), 1):
        with pytest.raises(ValueError) as e:
            TrainConfig(**{field: bad})
        msg = str(e.value)
        assert msg.startswith(f"{field}={bad!r}")
        assert all(repr(a) in msg for a in allowed), msg
    if None not in allowed:
        with pytest.raises(ValueError, match=f"{field}=None"):
            TrainConfig(**{field: None})


def test_a_new_literal_field_is_covered_without_new_code():
    @dataclasses.dataclass(frozen=True)
    class Extended(TrainConfig):
        mode: Literal["a", "b"] | None = None

    assert Extended(mode="b").mode == "b" and Extended().mode is None
    with pytest.raises(ValueError, match=r"mode='c'; choose one of \('a', 'b', None\)"):
        Extended(mode="c")


def test_default_hparams_resolves_its_config():
    for preset in ("paper", "official"):
        raw = TrainConfig(env="PointSpiralMaze", preset=preset)
        hp, hp_resolved = cfg.default_hparams(raw), cfg.default_hparams(cfg.resolve(raw))
        for f in dataclasses.fields(hp):
            np.testing.assert_array_equal(getattr(hp, f.name), getattr(hp_resolved, f.name))
    assert float(cfg.default_hparams(TrainConfig()).reward_max) == 0.0
    assert math.isinf(float(cfg.default_hparams(TrainConfig(preset="official")).reward_max))
    # the reward's margin: the reference's max + 0.1 in the official form, 0.3 in the paper
    # preset's "scaled" form, none in the raw paper form
    assert float(cfg.default_hparams(TrainConfig(preset="official")).reward_margin) == \
        pytest.approx(0.1)
    assert float(cfg.default_hparams(TrainConfig()).reward_margin) == pytest.approx(0.3)
    assert float(cfg.default_hparams(TrainConfig(reward_form="paper")).reward_margin) == 0.0
    assert float(cfg.default_hparams(TrainConfig(reward_margin=0.2)).reward_margin) == \
        pytest.approx(0.2)
    assert float(cfg.default_hparams(TrainConfig(env="PointSpiralMaze")).sac_adam_eps) == \
        np.float32(1e-8)


def test_removed_fields_and_one_constants_table():
    assert "log_every_rounds" not in {f.name for f in dataclasses.fields(TrainConfig)}
    with pytest.raises(TypeError):
        TrainConfig(log_every_rounds=1)
    assert not hasattr(sac, "ADAM_EPS")
    # REFERENCE §2: Adam ε 1e-2 for U, N and both Sawyer tasks, 1e-8 for Spiral and Ant.
    eps = {k: c.adam_eps for k, c in cfg.ENV_CONSTANTS.items()}
    assert eps == {"PointUMaze": 1e-2, "PointNMaze": 1e-2, "PointSpiralMaze": 1e-8,
                   "AntUMaze": 1e-8, "SawyerPegPush": 1e-2, "SawyerPegPickPlace": 1e-2}


@pytest.mark.parametrize("cli", ["train", "sweep"])
def test_every_flag_help_is_its_own(cli, capsys, monkeypatch):
    """tyro gives a field without its own comment the comment of the field above it, so a
    flag's help could describe another flag; no two flags may share a help text, and every
    flag has one."""
    import importlib
    import re

    import tyro

    Args = importlib.import_module(f"experiments.{cli}").Args
    monkeypatch.setenv("COLUMNS", "400")
    with pytest.raises(SystemExit):
        tyro.cli(Args, args=["--help"])
    helps: dict[str, str] = {}
    flag = None
    for line in capsys.readouterr().out.splitlines():
        row = line.strip("│ ╭╰─").strip()
        if row.startswith("--"):  # "--flag METAVAR   help", or the help on the next lines
            flag = row.split()[0].rstrip(",")
            parts = re.split(r"\s{2,}", row, maxsplit=1)
            helps[flag] = parts[1] if len(parts) > 1 else ""
        elif flag and row:
            helps[flag] += " " + row
    assert "--preset" in helps and "--alpgmm-history" in helps, sorted(helps)
    texts: dict[str, list[str]] = {}
    for f, h in helps.items():
        text = re.sub(r"\(default: .*\)$", "", h).strip()
        texts.setdefault(text, []).append(f)
    assert texts.pop("", []) == [], "flags without a help text"
    shared = {t: fs for t, fs in texts.items() if len(fs) > 1}
    assert not shared, shared


@pytest.mark.parametrize("lo,hi", [(0.0, 0.0), (1.0, -1.0), (math.nan, 0.0), (-1.0, math.nan)])
def test_critic_target_bounds_must_be_an_interval(lo, hi):
    with pytest.raises(ValueError, match=f"critic_target_min={lo}"):
        TrainConfig(critic_target_min=lo, critic_target_max=hi)
    hp = cfg.default_hparams(TrainConfig(critic_target_min=-100.0, critic_target_max=0.0))
    assert (float(hp.critic_target_min), float(hp.critic_target_max)) == (-100.0, 0.0)
    assert math.isinf(float(cfg.default_hparams(TrainConfig()).critic_target_max))


@pytest.mark.parametrize("field", WIDTH_FIELDS)
@pytest.mark.parametrize("bad", [64, (), (64, 0), (64, 2.5), [64, 64], (True,)])
def test_width_fields_reject_anything_but_positive_int_tuples(field, bad):
    """A width that is not a tuple of positive ints (`--set cnml_hidden=64`, a list, a zero or
    a float width) is rejected at construction with the field and the value named, instead of
    failing later inside a network's init."""
    with pytest.raises(ValueError, match=f"^{field}={re.escape(repr(bad))} (must be|is not of)"):
        TrainConfig(**{field: bad})
    TrainConfig(**{field: (3, 4)})  # and a good one is taken


@pytest.mark.parametrize("field,bad,kind", [
    ("num_envs", 4.0, "int"), ("num_envs", True, "int"), ("utd", "1", "float"),
    ("eval_with_collect", 1, "bool"), ("seed_steps", 1.5, "int | None"),
    ("critic_target_max", False, "float"), ("env_options", "timestep=0.01", "tuple[str, ...]"),
])
def test_fields_of_the_wrong_type_are_rejected_with_field_value_and_type(field, bad, kind):
    """The benchmarks' `--set FIELD=VALUE` takes any Python literal: a value of the wrong
    type is rejected at construction, naming the field, the value and the type, where it used to
    pass (4.0 envs) or fail later in an unrelated place."""
    with pytest.raises(ValueError, match=f"^{field}={re.escape(repr(bad))} is not of type "
                                         f"{re.escape(kind)}$"):
        TrainConfig(**{field: bad})


def test_numpy_scalars_and_ints_pass_the_type_check():
    """What sweeps and loaded configs hand over: numpy ints and floats, ints for floats."""
    TrainConfig(num_envs=np.int64(4), utd=np.float32(0.5), critic_target_max=0,
                eval_with_collect=np.bool_(True))
