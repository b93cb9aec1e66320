import json

import pytest

from mcjax.config import Config, ConfigError, config_hash, from_dict, load_config, to_dict


def test_defaults_are_the_code_variant_on_the_paper_tables():
    c = Config()
    assert c.variant == "code"
    assert c.scenario.dt_s == 0.25 and c.scenario.horizon == 20 and c.nmpc.horizon == 10
    assert c.scenario.sv_x0_m == (812.5, 772.5) and c.decision.d_min_m == 0.5
    # the authors' modelling choices (docs/design.md §3.1 rows 1-4, 6, 7, 9, 10) on mcjax's solvers
    assert c.decision.k_lon == (0.0, 0.3487, 0.8663)
    assert c.reachability.worst_case_acc_mps2 == 7.0
    assert c.decision.qp_objective == "current" and c.decision.terminal_margin_m == 23.0
    assert c.decision.cost_integral == "trapezoid" and c.reachability.method == "coarse_spline"
    assert c.reachability.occupancy_y_m == (4.2, 8.0)
    assert (c.nmpc.solver, c.nmpc.layout, c.nmpc.warm_start) == ("fatrop", "stagewise", "shift")
    assert c.decision.qp_solver == "closed_form" and c.nmpc.on_failure == "shift_previous"


def test_paper_variant_is_the_text_and_explicit_keys_win():
    c = from_dict({"variant": "paper"})
    assert c.decision.k_lon == (0.0, 0.3847, 0.8663)
    assert c.reachability.worst_case_acc_mps2 == pytest.approx(0.71 * 9.8)
    assert c.reachability.method == "exact" and c.decision.terminal_margin_m == 4.3
    assert c.decision.qp_objective == "horizon" and c.decision.cost_integral == "sum"
    assert c.nmpc.solver == "fatrop"  # the solvers are mcjax's own in paper as in code
    c2 = from_dict({"variant": "paper", "reachability": {"method": "coarse_spline"}})
    assert c2.reachability.method == "coarse_spline" and c2.decision.terminal_margin_m == 4.3


def test_reference_variant_is_code_with_the_authors_solver_calls():
    c = from_dict({"variant": "reference"})
    assert (c.nmpc.layout, c.nmpc.solver, c.nmpc.warm_start) == ("opti", "ipopt", "none")
    assert (c.nmpc.on_failure, c.nmpc.advance) == ("use_iterate", "prediction")
    assert c.decision.qp_solver == "opti"
    code = Config()
    assert c.reachability == code.reachability and c.decision.k_lon == code.decision.k_lon


@pytest.mark.parametrize("data,key", [
    ({"variant": "reference", "nmpc": {"solver": "fatrop"}}, "nmpc.solver"),
    ({"variant": "reference", "nmpc": {"warm_start": "shift"}}, "nmpc.warm_start"),
    ({"variant": "reference", "decision": {"qp_objective": "horizon"}}, "decision.qp_objective"),
])
def test_the_authors_layouts_reject_settings_they_cannot_have(data, key):
    with pytest.raises(ConfigError) as e:
        from_dict(data)
    assert str(e.value).startswith(key)


def test_replace_keeps_explicit_values_across_variant_switch():
    c = Config().replace(**{"decision.d_min_m": 1.0})
    c2 = c.replace(variant="paper")
    assert c2.decision.d_min_m == 1.0 and c2.decision.qp_objective == "horizon"


@pytest.mark.parametrize("data,key", [
    ({"decision": {"foo": 1}}, "decision.foo"),
    ({"decision": {"d_min_m": "x"}}, "decision.d_min_m"),
    ({"scenario": {"steps": 0}}, "scenario.steps"),
    ({"scenario": {"dt_s": -0.1}}, "scenario.dt_s"),
    ({"scenario": {"horizon": 0}}, "scenario.horizon"),
    ({"variant": "nope"}, "variant"),
    ({"reachability": {"method": "polytope"}}, "reachability.method"),
    ({"scenario": {"sv_v0_mps": [30.0]}}, "scenario.sv_v0_mps"),
    ({"decision": {"qp_solver": "nosuch"}}, "decision.qp_solver"),
    ({"scenario": {"dt_s": float("nan")}}, "scenario.dt_s"),
])
def test_bad_values_name_the_dotted_key(data, key):
    with pytest.raises(ConfigError) as e:
        from_dict(data)
    assert str(e.value).startswith(key)


def test_serialisable_and_hashable():
    c = from_dict({"variant": "paper"})
    blob = json.dumps(to_dict(c))
    assert from_dict(json.loads(blob)) == c
    assert hash(c) == hash(from_dict(json.loads(blob)))
    assert config_hash(c) != config_hash(Config())


def test_toml_file_and_overrides(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('variant = "code"\n[decision]\nd_min_m = 0.7\n')
    c = load_config(p, {"nmpc.solver": "ipopt", "decision.d_min_m": 0.9})
    assert c.decision.d_min_m == 0.9 and c.variant == "code"
    bad = tmp_path / "bad.toml"
    bad.write_text("[decision\n")
    with pytest.raises(ConfigError, match="malformed TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")


def test_direct_construction_applies_the_variant_preset():
    c = Config(variant="paper")
    assert c.decision.k_lon[1] == 0.3847 and c.reachability.method == "exact"
    assert c == from_dict({"variant": "paper"})
    assert c.replace(**{"decision.d_min_m": 1.0}).decision.k_lon[1] == 0.3847
    assert Config().decision.k_lon[1] == 0.3487
    assert Config(variant="reference") == from_dict({"variant": "reference"})
