import json

import pytest

from mcjax.config import Config, ConfigError, config_hash, from_dict, load_config, to_dict


def test_defaults_are_the_paper_tables():
    c = Config()
    assert c.scenario.dt_s == 0.25 and c.scenario.horizon == 20 and c.nmpc.horizon == 10
    assert c.decision.k_lon == (0.0, 0.3847, 0.8663)
    assert c.reachability.worst_case_acc_mps2 == pytest.approx(0.71 * 9.8)
    assert c.scenario.sv_x0_m == (812.5, 772.5)


def test_code_variant_sets_the_spec_rows_and_explicit_keys_win():
    c = from_dict({"variant": "code"})
    assert c.decision.k_lon[1] == 0.3487
    assert c.reachability.method == "coarse_spline"
    assert c.reachability.worst_case_acc_mps2 == 7.0
    c2 = from_dict({"variant": "code", "reachability": {"method": "exact"}})
    assert c2.reachability.method == "exact" and c2.decision.terminal_margin_m == 23.0


def test_replace_keeps_explicit_values_across_variant_switch():
    c = Config().replace(**{"decision.d_min_m": 1.0})
    c2 = c.replace(variant="code")
    assert c2.decision.d_min_m == 1.0 and c2.decision.qp_objective == "current"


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
    c = from_dict({"variant": "code"})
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
    c = Config(variant="code")
    assert c.decision.k_lon[1] == 0.3487 and c.reachability.method == "coarse_spline"
    assert c == from_dict({"variant": "code"})
    assert c.replace(**{"decision.d_min_m": 1.0}).decision.k_lon[1] == 0.3487
    assert Config().decision.k_lon[1] == 0.3847
