"""Config dataclasses: presets, validation messages, dict round trip; schema helpers."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from nuplan_pidimt.config import PRESETS, FeatureConfig, ModelConfig, MoEConfig, get_preset
from nuplan_pidimt.schema import expected_shapes, random_batch, validate_batch


def test_base_preset_is_the_paper() -> None:
    cfg = get_preset("base")
    assert (cfg.d_model, cfg.num_heads, cfg.encoder_depth, cfg.decoder_depth) == (192, 6, 3, 3)
    assert cfg.block_order == ("mamba", "self_attn", "gated_mlp", "cross_attn", "moe")
    assert cfg.phnn.enabled and cfg.uses_mamba and cfg.uses_moe


def test_ablation_presets_switch_one_thing() -> None:
    assert not get_preset("no_moe").uses_moe and get_preset("no_moe").uses_mamba
    assert not get_preset("no_mamba").uses_mamba and get_preset("no_mamba").uses_moe
    assert get_preset("dimt_moe") == dataclasses.replace(get_preset("base"), phnn=dataclasses.replace(
        get_preset("base").phnn, enabled=False))  # base without PHNN
    assert get_preset("dit").block_order == ("self_attn", "gated_mlp", "cross_attn", "mlp")
    assert get_preset("dit_moe").block_order == ("self_attn", "gated_mlp", "cross_attn", "moe")  # Table 3 SA-CA-MoE
    orders = {get_preset(n).block_order.index("mamba") for n in
              ("order_sa_mamba_ca_moe", "order_sa_ca_mamba_moe", "dimt_moe")}
    assert orders == {0, 1, 3}


def test_every_preset_is_a_different_network() -> None:
    names = sorted(PRESETS)
    same = [(a, b) for i, a in enumerate(names) for b in names[i + 1:] if PRESETS[a] == PRESETS[b]]
    assert not same, same
    for gone in ("order_sa_ca_moe", "order_mamba_sa_ca_moe", "no_phnn"):  # the duplicate names removed
        with pytest.raises(ValueError, match="unknown model preset"):
            get_preset(gone)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_dict_round_trip(name: str) -> None:
    cfg = get_preset(name)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg


def test_unknown_preset_and_keys_are_named() -> None:
    with pytest.raises(ValueError, match="unknown model preset 'huge'"):
        get_preset("huge")
    d = get_preset("small").to_dict()
    d["moe"]["n_experts"] = 3
    with pytest.raises(ValueError, match="n_experts"):
        ModelConfig.from_dict(d)


def test_validation_names_the_bad_value() -> None:
    with pytest.raises(ValueError, match="top_k=5"):
        MoEConfig(num_shallow_experts=4, top_k=5)
    with pytest.raises(ValueError, match="divisible"):
        dataclasses.replace(get_preset("small"), num_heads=5)
    with pytest.raises(ValueError, match="unknown sub-path"):
        dataclasses.replace(get_preset("small"), block_order=("mamba", "conv", "cross_attn"))
    with pytest.raises(ValueError, match="num_predicted_neighbors=40"):
        FeatureConfig(num_neighbors=32, num_predicted_neighbors=40)


def test_random_batch_matches_schema_and_validation_catches_errors() -> None:
    cfg = FeatureConfig(num_neighbors=4, num_predicted_neighbors=2, num_lanes=6, lane_points=5, num_route_lanes=3)
    batch = random_batch(cfg, batch_size=2, generator=torch.Generator().manual_seed(0))
    validate_batch(batch, cfg, require_targets=True)
    assert batch["agents_past"].shape == (2,) + expected_shapes(cfg)["agents_past"][0]
    bad = dict(batch)
    bad["lanes"] = batch["lanes"].clone()
    bad["lanes"][0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="lanes.*non-finite"):
        validate_batch(bad, cfg)
    bad = dict(batch)
    del bad["route_lanes_mask"]
    with pytest.raises(ValueError, match="route_lanes_mask"):
        validate_batch(bad, cfg)
    # padding is zero and masked
    invalid = ~batch["agents_past_mask"]
    assert torch.all(batch["agents_past"][invalid] == 0)


# --- real numbers: NaN / inf / non-integers / non-bools are refused, naming the field ---------------------------
NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize("cls, kwargs, field", [
    ("SamplerConfig", {"temperature": NAN}, "SamplerConfig.temperature"),
    ("SamplerConfig", {"temperature": INF}, "SamplerConfig.temperature"),
    ("SamplerConfig", {"steps": 1.5}, "SamplerConfig.steps"),
    ("SamplerConfig", {"order": 2.5}, "SamplerConfig.order"),
    ("CollisionGuidanceConfig", {"margin_m": INF}, "CollisionGuidanceConfig.margin_m"),
    ("CollisionGuidanceConfig", {"margin_m": NAN}, "CollisionGuidanceConfig.margin_m"),
    ("CollisionGuidanceConfig", {"horizon_s": NAN}, "CollisionGuidanceConfig.horizon_s"),
    ("CollisionGuidanceConfig", {"max_accel_mps2": NAN}, "CollisionGuidanceConfig.max_accel_mps2"),
    ("CollisionGuidanceConfig", {"iterations": 2.0}, "CollisionGuidanceConfig.iterations"),
    ("CollisionGuidanceConfig", {"in_solver": "yes"}, "CollisionGuidanceConfig.in_solver"),
    ("CollisionGuidanceConfig", {"delay_exponent": INF}, "CollisionGuidanceConfig.delay_exponent"),
    ("SpeedSmoothingConfig", {"jerk_weight": NAN}, "SpeedSmoothingConfig.jerk_weight"),
    ("SpeedSmoothingConfig", {"onset_max_jerk_mps3": -INF}, "SpeedSmoothingConfig.onset_max_jerk_mps3"),
    ("SpeedSmoothingConfig", {"bound_iterations": 1.5}, "SpeedSmoothingConfig.bound_iterations"),
    ("SpeedSmoothingConfig", {"never_slower": 1}, "SpeedSmoothingConfig.never_slower"),
    ("PHNNConfig", {"step_dt_s": NAN}, "PHNNConfig.step_dt_s"),
    ("PHNNConfig", {"enabled": "yes"}, "PHNNConfig.enabled"),
    ("PHNNConfig", {"num_steps": 2.5}, "PHNNConfig.num_steps"),
    ("MoEConfig", {"gate_noise_std": NAN}, "MoEConfig.gate_noise_std"),
    ("MoEConfig", {"top_k": 1.5}, "MoEConfig.top_k"),
    ("DiffusionConfig", {"t_min": NAN}, "DiffusionConfig.t_min"),
    ("DiffusionConfig", {"beta_max": INF}, "DiffusionConfig.beta_max"),
    ("DiffusionConfig", {"ego_loss_weight": NAN}, "DiffusionConfig.ego_loss_weight"),
    ("MambaConfig", {"d_state": 16.0}, "MambaConfig.d_state"),
    ("ModelConfig", {"ego_state_dropout": NAN}, "ModelConfig.ego_state_dropout"),
    ("ModelConfig", {"mlp_ratio": INF}, "ModelConfig.mlp_ratio"),
    ("ModelConfig", {"residual_scale_depth": "no"}, "ModelConfig.residual_scale_depth"),
])
def test_values_that_are_not_real_numbers_are_refused_naming_the_field(cls, kwargs, field) -> None:
    import nuplan_pidimt.config as config

    with pytest.raises(ValueError, match=field.replace(".", r"\.")) as err:
        getattr(config, cls)(**kwargs)
    assert repr(next(iter(kwargs.values()))) in str(err.value)  # the bad value is shown


def test_check_number_helper() -> None:
    import numpy as np

    from nuplan_pidimt.config import check_bool, check_number

    check_number("X", "a", 0.5, 0, 1)
    check_number("X", "a", np.float32(0.5), 0, 1)
    check_number("X", "n", np.int64(3), 1, integer=True)
    check_number("X", "a", None, 0, optional=True)
    for bad in (NAN, INF, -INF, "1", True, None):
        with pytest.raises(ValueError, match=r"X\.a must be a finite number >= 0"):
            check_number("X", "a", bad, 0)
    with pytest.raises(ValueError, match=r"X\.a must be a finite number > 0 and < 1, got 1"):
        check_number("X", "a", 1, 0, 1, low_open=True, high_open=True)
    with pytest.raises(ValueError, match=r"X\.n must be an integer >= 1, got 2\.0"):
        check_number("X", "n", 2.0, 1, integer=True)
    check_bool("X", "b", False)
    check_bool("X", "b", None, optional=True)
    with pytest.raises(ValueError, match=r"X\.b must be true or false, got 'yes'"):
        check_bool("X", "b", "yes")


# --- one serialisation mixin, one temperature default -----------------------------------------------------------
def test_config_classes_with_a_dict_form_share_the_mixin() -> None:
    from nuplan_pidimt.config import SerialisationMixin
    from nuplan_pidimt.refine.config import RefineConfig
    from nuplan_pidimt.training.train_config import TrainConfig

    for cls in (ModelConfig, RefineConfig, TrainConfig):
        assert issubclass(cls, SerialisationMixin), cls
        assert "to_dict" not in vars(cls), cls  # not copied per class
    assert "from_dict" not in vars(ModelConfig) and "from_dict" not in vars(RefineConfig)
    refine = RefineConfig(mode="refine_only", tie_tolerance=0.1)
    assert RefineConfig.from_dict(refine.to_dict()) == refine
    train = TrainConfig.from_dict({"output_dir": "/o", "model_overrides": {"moe": {"top_k": 1}}})
    assert TrainConfig.from_dict(train.to_dict()) == train


def test_refine_config_has_no_forecast_option() -> None:
    from nuplan_pidimt.refine.config import RefineConfig

    with pytest.raises(ValueError, match=r"unknown key\(s\) \['forecast'\]"):
        RefineConfig.from_dict({"forecast": "predictions"})


def test_validation_samples_at_the_planner_default_temperature() -> None:
    from nuplan_pidimt.config import DEFAULT_TEMPERATURE, SamplerConfig
    from nuplan_pidimt.training.train_config import TrainConfig

    assert DEFAULT_TEMPERATURE == 0.0
    assert TrainConfig(output_dir="/o").val_temperature == DEFAULT_TEMPERATURE
    assert TrainConfig.from_dict({"output_dir": "/o", "val_temperature": None}).val_temperature == DEFAULT_TEMPERATURE
    assert TrainConfig(output_dir="/o", val_temperature=0.5).val_temperature == 0.5
    # the model's own sampler default stays (checkpoints store it; sample_plans without a temperature reads it)
    assert SamplerConfig().temperature == 0.5
