"""The parameter pytree: Table 1 values, provenance, overrides, files and validation."""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import biglide_jax as bj

# MODEL.md, Table 1 (J1 with erratum 4 applied).
TABLE1 = {
    "m": 0.034,
    "m1": 0.8040,
    "m2": 0.7940,
    "ms1": 0.0045,
    "ms2": 0.0043,
    "J1": 2.22643e-4,
    "J2": 2.539e-4,
    "g": 9.81,
    "a": 0.07,
    "dm_paper": 0.816,
}

# Names MODEL.md says the paper does not give: they must not claim the paper as source.
NOT_IN_PAPER = (
    "a", "J1", "m_a", "b", "k_t", "b_t", "Gfs", "Gfc", "vs", "v_eps", "y_min", "y_margin",
    "x_max", "stroke", "zeta_t", "x_ref", "y_ref",
)
# The only names that may cite the paper (Table 1 and section 4.1's 29 rad/s).
MAY_BE_PAPER = {"m", "m1", "m2", "ms1", "ms2", "J2", "g", "dm_paper", "omega_r"}


# --------------------------------------------------------------------------------------
# Defaults and provenance
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name, value", sorted(TABLE1.items()))
def test_paper_params_table1(name, value):
    p = bj.paper_params()
    assert float(getattr(p, name)) == pytest.approx(value, rel=1e-12, abs=0.0)


def test_j1_erratum_applied():
    # Table 1 prints 222.643e-4, impossible for a 0.07 m strut; the code uses 2.22643e-4.
    p = bj.paper_params()
    assert float(p.J1) == pytest.approx(2.22643e-4, rel=1e-12)
    assert float(p.J1) / float(p.ms1) < float(p.a)  # radius of gyration^2 / lever < length
    assert bj.PARAM_INFO["J1"].source != "paper"
    assert "erratum" in bj.PARAM_INFO["J1"].reason.lower() or "222.643" in bj.PARAM_INFO["J1"].reason


def test_paper_params_is_valid_and_fresh():
    p = bj.paper_params()
    assert bj.validate(p) is p
    assert bj.paper_params() == p


def test_param_info_covers_every_name():
    assert set(bj.PARAM_INFO) == set(bj.PARAM_NAMES)
    assert len(bj.PARAM_NAMES) == len(set(bj.PARAM_NAMES))
    for name in bj.PARAM_NAMES:
        info = bj.PARAM_INFO[name]
        assert isinstance(info.unit, str) and info.unit.strip(), name
        assert info.source in ("paper", "assumption", "calibrated"), (name, info.source)
        assert info.meaning.strip(), name


@pytest.mark.parametrize("name", bj.PARAM_NAMES)
def test_non_paper_values_are_marked_with_a_reason(name):
    info = bj.PARAM_INFO[name]
    if info.source != "paper":
        assert info.source in ("assumption", "calibrated")
        assert len(info.reason.strip()) > 5, f"{name} is an {info.source} without a reason"
    else:
        assert name in MAY_BE_PAPER, f"{name} claims the paper as its source"


@pytest.mark.parametrize("name", NOT_IN_PAPER)
def test_assumptions_are_not_attributed_to_the_paper(name):
    assert bj.PARAM_INFO[name].source in ("assumption", "calibrated")


def test_stiffness_and_damping_are_calibrated():
    assert bj.PARAM_INFO["k_t"].source == "calibrated"
    assert bj.PARAM_INFO["b_t"].source == "calibrated"


def test_as_dict_roundtrip():
    p = bj.paper_params()
    d = p.as_dict()
    assert tuple(d) == bj.PARAM_NAMES
    assert bj.params_from_mapping(d) == bj.Params(**d)


# --------------------------------------------------------------------------------------
# Pytree and immutability
# --------------------------------------------------------------------------------------


def test_params_is_a_pytree_of_every_field():
    p = bj.paper_params()
    leaves, treedef = jax.tree_util.tree_flatten(p)
    assert len(leaves) == len(bj.PARAM_NAMES)
    assert leaves == [getattr(p, n) for n in bj.PARAM_NAMES]
    doubled = jax.tree_util.tree_map(lambda v: 2.0 * v, p)
    assert isinstance(doubled, bj.Params)
    assert float(doubled.m1) == pytest.approx(2 * 0.804)
    back = jax.tree_util.tree_unflatten(treedef, leaves)
    assert back == p


def test_params_passes_through_jit_and_grad():
    p = bj.paper_params()
    f = jax.jit(lambda q: q.m * q.g + q.lam1)
    assert float(f(p)) == pytest.approx(0.034 * 9.81 + 0.0045 / 0.07)
    grads = jax.grad(lambda q: q.m * q.g)(jax.tree_util.tree_map(jnp.asarray, p))
    assert isinstance(grads, bj.Params)
    assert float(grads.m) == pytest.approx(9.81)
    assert float(grads.m1) == 0.0


def test_params_vmap_over_a_batch():
    p = bj.paper_params()
    batch = p.replace(m=jnp.array([0.03, 0.04, 0.05]))
    out = jax.vmap(lambda q: q.m * 2.0, in_axes=(bj.Params(**{n: (0 if n == "m" else None) for n in bj.PARAM_NAMES}),))(batch)
    np.testing.assert_allclose(np.asarray(out), [0.06, 0.08, 0.10])


def test_params_frozen():
    p = bj.paper_params()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.m = 1.0  # type: ignore[misc]
    with pytest.raises((dataclasses.FrozenInstanceError, AttributeError)):
        p.k_t = 0.0  # type: ignore[misc]
    assert float(p.m) == 0.034


def test_replace_copies_and_refuses_unknown_names():
    p = bj.paper_params()
    q = p.replace(m=0.05)
    assert float(q.m) == 0.05 and float(p.m) == 0.034
    with pytest.raises(bj.ParameterError, match="mass"):
        p.replace(mass=1.0)


# --------------------------------------------------------------------------------------
# Overrides from mappings and files
# --------------------------------------------------------------------------------------


def test_params_from_mapping_applies_overrides():
    p = bj.params_from_mapping({"m_a": 0.3, "b": 0.5, "Gfs": 0.4})
    assert float(p.m_a) == 0.3 and float(p.b) == 0.5 and float(p.Gfs) == 0.4
    base = bj.paper_params()
    for name in bj.PARAM_NAMES:
        if name not in ("m_a", "b", "Gfs"):
            assert float(getattr(p, name)) == float(getattr(base, name)), name


def test_params_from_mapping_uses_base_and_params_table():
    base = bj.paper_params().replace(m=0.05)
    p = bj.params_from_mapping({"params": {"g": 9.0}}, base=base)
    assert float(p.g) == 9.0 and float(p.m) == 0.05


def test_params_from_mapping_accepts_ints_and_numpy():
    p = bj.params_from_mapping({"m1": 1, "m2": np.float64(0.9)})
    assert float(p.m1) == 1.0 and float(p.m2) == 0.9


def _write(path, text):
    path.write_text(text)
    return path


def test_load_params_toml_flat(tmp_path):
    f = _write(tmp_path / "p.toml", "m_a = 0.35\nk_t = 150.0\nb = 1\n")
    p = bj.load_params(f)
    assert float(p.m_a) == 0.35 and float(p.k_t) == 150.0 and float(p.b) == 1.0
    assert float(p.m1) == 0.804


def test_load_params_toml_params_table(tmp_path):
    f = _write(tmp_path / "p.toml", "[params]\nm = 0.05\nzeta_t = 0.6\n")
    p = bj.load_params(str(f))
    assert float(p.m) == 0.05 and float(p.zeta_t) == 0.6


def test_load_params_json_flat_and_table(tmp_path):
    f1 = _write(tmp_path / "a.json", json.dumps({"Gfc": 0.1, "vs": 0.02}))
    p1 = bj.load_params(f1)
    assert float(p1.Gfc) == 0.1 and float(p1.vs) == 0.02
    f2 = _write(tmp_path / "b.JSON", json.dumps({"params": {"stroke": 0.3}}))
    p2 = bj.load_params(f2)
    assert float(p2.stroke) == 0.3


def test_load_params_with_base(tmp_path):
    f = _write(tmp_path / "p.toml", "b = 0.1\n")
    p = bj.load_params(f, base=bj.paper_params().replace(m=0.05))
    assert float(p.b) == 0.1 and float(p.m) == 0.05


def test_load_params_validates_file_values(tmp_path):
    f = _write(tmp_path / "p.toml", "m = -0.1\n")
    with pytest.raises(bj.ParameterError, match=r"\bm\b.*-0\.1"):
        bj.load_params(f)


# --------------------------------------------------------------------------------------
# Bad inputs: every one raises ParameterError naming the parameter and the value
# --------------------------------------------------------------------------------------

BAD_VALUES = [
    ("m", 0.0),
    ("m", -0.034),
    ("m1", 0.0),
    ("m1", -1.0),
    ("m_a", 0.0),
    ("m_a", -0.4),
    ("a", 0.0),
    ("a", -0.07),
    ("m_a", 0.804),  # m_a >= m1
    ("m_a", 0.9),
    ("m_a", 0.8),  # below m1 = 0.804 but not below m2 = 0.794
    ("k_t", -1.0),
    ("b_t", -0.5),
    ("b", -0.2),
    ("Gfs", -0.1),
    ("Gfc", 0.5),  # Gfc > Gfs = 0.3
    ("stroke", 0.1),  # < x_max + a = 0.15
    ("stroke", 0.14),
]


@pytest.mark.parametrize("name, value", BAD_VALUES)
def test_bad_value_raises_naming_parameter_and_value(name, value):
    with pytest.raises(bj.ParameterError) as err:
        bj.params_from_mapping({name: value})
    msg = str(err.value)
    assert name in msg
    assert f"{value:g}" in msg, msg


def test_m_a_rule_names_the_mass_it_breaks():
    with pytest.raises(bj.ParameterError, match="m1"):
        bj.params_from_mapping({"m_a": 0.9})
    with pytest.raises(bj.ParameterError, match="m2"):
        bj.params_from_mapping({"m_a": 0.8})


def test_gfc_rule_names_gfs():
    with pytest.raises(bj.ParameterError, match="Gfs"):
        bj.params_from_mapping({"Gfc": 0.5})
    # Gfc == Gfs is allowed (no Stribeck dip), and so is a raised Gfs.
    bj.params_from_mapping({"Gfc": 0.3})
    bj.params_from_mapping({"Gfc": 0.5, "Gfs": 0.6})


def test_stroke_rule_follows_x_max_and_a():
    with pytest.raises(bj.ParameterError, match="stroke"):
        bj.params_from_mapping({"x_max": 0.15})  # needs stroke >= 0.22
    bj.params_from_mapping({"x_max": 0.15, "stroke": 0.3})
    bj.params_from_mapping({"stroke": 0.16})


def test_zero_damping_and_friction_are_allowed():
    p = bj.params_from_mapping({"b": 0.0, "b_t": 0.0, "Gfs": 0.0, "Gfc": 0.0})
    assert float(p.b) == float(p.b_t) == float(p.Gfs) == float(p.Gfc) == 0.0


@pytest.mark.parametrize("name", ["m", "k_t", "a", "b"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_raises(name, value):
    with pytest.raises(bj.ParameterError) as err:
        bj.params_from_mapping({name: value})
    msg = str(err.value)
    assert name in msg
    assert str(value) in msg or "finite" in msg


def test_nan_message_names_value():
    with pytest.raises(bj.ParameterError, match=r"m1 = nan"):
        bj.params_from_mapping({"m1": float("nan")})


@pytest.mark.parametrize("value", ["heavy", None, [0.1, 0.2], {"x": 1}])
def test_non_number_raises(value):
    with pytest.raises(bj.ParameterError) as err:
        bj.params_from_mapping({"m": value})
    msg = str(err.value)
    assert "m" in msg and repr(value) in msg


def test_string_in_toml_raises(tmp_path):
    f = _write(tmp_path / "p.toml", 'm = "heavy"\n')
    with pytest.raises(bj.ParameterError, match=r"m = 'heavy'"):
        bj.load_params(f)


def test_validate_catches_nan_in_replace():
    with pytest.raises(bj.ParameterError, match="k_t"):
        bj.validate(bj.paper_params().replace(k_t=float("nan")))


def test_validate_batched_params():
    p = bj.paper_params().replace(m=np.array([0.03, 0.04]))
    assert bj.validate(p) is p
    with pytest.raises(bj.ParameterError, match=r"m = -0\.01"):
        bj.validate(bj.paper_params().replace(m=np.array([0.03, -0.01])))


@pytest.mark.parametrize("key", ["mass", "K_t", "omega"])
def test_unknown_key_raises_and_lists_allowed(key):
    with pytest.raises(bj.ParameterError) as err:
        bj.params_from_mapping({key: 1.0})
    msg = str(err.value)
    assert key in msg
    assert "allowed" in msg and "k_t" in msg and "m_a" in msg


def test_unknown_key_in_file(tmp_path):
    f = _write(tmp_path / "p.toml", "[params]\nfoo = 1.0\n")
    with pytest.raises(bj.ParameterError, match="foo"):
        bj.load_params(f)


def test_params_table_mixed_with_flat_keys_is_refused(tmp_path):
    f = _write(tmp_path / "p.toml", "m = 0.05\n[params]\nb = 0.1\n")
    with pytest.raises(bj.ParameterError, match="params"):
        bj.load_params(f)


def test_non_mapping_raises():
    with pytest.raises(bj.ParameterError):
        bj.params_from_mapping([("m", 0.1)])  # type: ignore[arg-type]


def test_missing_file(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(bj.ParameterError) as err:
        bj.load_params(path)
    assert "nope.toml" in str(err.value)


def test_directory_is_not_a_file(tmp_path):
    with pytest.raises(bj.ParameterError):
        bj.load_params(tmp_path)


def test_malformed_toml(tmp_path):
    f = _write(tmp_path / "bad.toml", "m = = 0.1\n[params\n")
    with pytest.raises(bj.ParameterError) as err:
        bj.load_params(f)
    assert "bad.toml" in str(err.value) and "malformed" in str(err.value)


def test_malformed_json(tmp_path):
    f = _write(tmp_path / "bad.json", '{"m": 0.1,,}')
    with pytest.raises(bj.ParameterError) as err:
        bj.load_params(f)
    assert "bad.json" in str(err.value) and "malformed" in str(err.value)


def test_json_top_level_not_an_object(tmp_path):
    f = _write(tmp_path / "list.json", "[1, 2]")
    with pytest.raises(bj.ParameterError, match="list.json"):
        bj.load_params(f)


@pytest.mark.parametrize("suffix", [".yaml", ".txt", ".ini", ""])
def test_unknown_extension(tmp_path, suffix):
    f = _write(tmp_path / f"params{suffix}", "m = 0.1\n")
    with pytest.raises(bj.ParameterError) as err:
        bj.load_params(f)
    msg = str(err.value)
    assert "unknown format" in msg and ".toml" in msg and ".json" in msg
    if suffix:
        assert suffix in msg


def test_errors_are_value_errors():
    assert issubclass(bj.ParameterError, bj.BiglideError)
    assert issubclass(bj.ParameterError, ValueError)
