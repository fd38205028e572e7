"""The optimizer presets: the default is domain-randomized within its time budget, ``quick``
is the faster nominal-only look, ``ci`` stays tiny; every preset validates."""

from __future__ import annotations

import pytest

import spider_deploy.config as C
from retarget.config import PRESETS, OptimizerConfig, preset, usable_cores
from retarget.pipeline import PipelineConfig
from retarget.robust import VARIATION_FIELDS, sample_variations
from spider_deploy.errors import ConfigError


def _rollouts(cfg: OptimizerConfig) -> float:
    """Rollout steps per second of demo at most: samples x worlds x horizon steps x
    iterations per tick, over the tick's length (5 ms steps)."""
    dt = 0.005
    per_tick = cfg.n_samples * cfg.variations.n_variations * cfg.horizon_steps(dt) * cfg.max_iterations
    return per_tick / cfg.tick


def test_the_default_preset_is_domain_randomized():
    assert PipelineConfig().preset == "cpu"
    cpu = preset("cpu")
    v = cpu.variations
    assert v.n_variations - 1 >= 3  # three drawn worlds besides the nominal one
    vs = sample_variations(v)
    # every drawn world differs from the nominal one in mass, friction, servo stiffness and
    # start offset, and the draws span each range (one per stratum)
    for name, (lo, hi) in (("mass_scale", v.mass_scale), ("friction_scale", v.friction_scale),
                           ("kp_scale", v.kp_scale)):
        col = vs.column(name)[1:]
        assert len(set(col.round(6))) == v.n_variations - 1 and col.min() >= lo and col.max() <= hi
        assert col.min() < lo + (hi - lo) / 3 and col.max() > hi - (hi - lo) / 3
    assert (abs(vs.column("offset_x")[1:]) + abs(vs.column("offset_y")[1:]) > 0).all()
    assert set(VARIATION_FIELDS) >= {"mass_scale", "friction_scale", "kp_scale", "latency"}
    assert v.score in ("worst", "cvar")


def test_the_default_costs_at_most_three_quick_looks():
    # the default: twice the quick look's rollouts per iteration, 1.5x its iteration cap
    # (12 against 8) and a later early stop (6 against 4), the budget DexMV seed 1 needed
    cpu, quick = preset("cpu"), preset("quick")
    assert quick.variations.n_variations == 1
    assert _rollouts(cpu) <= 3 * _rollouts(quick)
    assert cpu.horizon == quick.horizon and cpu.max_iterations > quick.max_iterations
    assert cpu.min_iterations > quick.min_iterations


def test_ci_stays_tiny_and_presets_use_every_core():
    ci = preset("ci")
    assert _rollouts(ci) <= _rollouts(preset("quick")) / 10 and ci.n_threads == 1
    for name in ("paper", "cpu", "quick"):
        assert PRESETS[name].n_threads is None and PRESETS[name].threads == usable_cores()
    assert PipelineConfig(threads=1).optimizer_config().threads == 1
    with pytest.raises(ConfigError, match="threads"):
        PipelineConfig(threads=0)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_round_trips_its_plain_data(name):
    cfg = preset(name)
    assert C.from_dict(OptimizerConfig, C.to_dict(cfg)) == cfg
    with pytest.raises(ConfigError, match="unknown optimizer preset"):
        preset(name + "_nope")


def test_a_nested_override_changes_only_the_keys_it_names():
    cfg = preset("cpu")
    out = C.replace(cfg, variations={"object_offset": 0.02})
    assert out.variations.object_offset == 0.02
    # the preset's other variation settings stay (a shallow merge reset them to the defaults)
    assert out.variations.score == "cvar" and out.variations.n_variations == 4
    assert out.guidance == cfg.guidance and out.n_samples == cfg.n_samples
    # the same through the pipeline's optimizer_overrides (retarget --set)
    from retarget.pipeline_config import PipelineConfig

    var = PipelineConfig(optimizer_overrides={"variations": {"object_offset": 0.02}}).optimizer_config().variations
    assert (var.object_offset, var.score, var.cvar_alpha) == (0.02, "cvar", 0.5)


def test_a_nested_override_refuses_unknown_keys_and_a_whole_config_replaces():
    from retarget.config import VariationConfig

    with pytest.raises(ConfigError, match="unknown key"):
        C.replace(preset("cpu"), variations={"offset": 0.02})
    out = C.replace(preset("cpu"), variations=VariationConfig(n_variations=2))
    assert out.variations.score == "worst"  # a config object given whole is taken whole
