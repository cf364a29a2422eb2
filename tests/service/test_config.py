"""ReconConfig and load_config of service/config.py: validation, the solver choice, TOML files.

Every bad value is an InputError whose text is one line naming the field (``config: <field>
...``); a config file's problems name the file.  Overrides (the command line) win over the file
and None means "not given".
"""
import dataclasses

import pytest
from helpers.messages import assert_readable

from blochmap.service.config import FIELDS, ReconConfig, load_config
from blochmap.service.errors import InputError


def test_defaults_are_valid_frozen_and_name_every_field():
    config = ReconConfig()
    assert set(config.to_dict()) == FIELDS == {f.name for f in dataclasses.fields(ReconConfig)}
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.steps = 3
    assert ReconConfig().scales == {} and ReconConfig().scales is not config.scales


POSITIVE_WHOLE = ("steps", "first_inner", "max_inner", "power_iterations", "spokes_per_frame",
                  "trs_per_frame", "virtual_coils", "slice_spins")
POSITIVE = ("alpha0", "kss", "t1_init", "t2_init", "rtol")
NON_NEGATIVE = ("alpha_min", "wavelet_weight", "smoothing", "edge_threshold", "mask_threshold",
                "refine_threshold")


def _cases():
    for name in POSITIVE_WHOLE:
        for value in (0, -3, 2.5, "4", True):
            yield name, value, "whole number >= 1"
    for name in POSITIVE:
        for value in (0, -1.0, float("nan"), "1.0", True, None):
            yield name, value, "positive number"
    for name in NON_NEGATIVE:
        for value in (-1e-3, float("nan"), "0.1", False):
            yield name, value, ">= 0"
    for value in (-1, 1.5, "2"):
        yield "refine_step", value, "whole number >= 0"
    for value in (-0.1, 1.5, float("nan"), "1"):
        yield "kspace_taper", value, "in [0, 1]"
    for value in (0.5, 0, float("nan"), "3"):
        yield "reduction", value, ">= 1"
    yield "regularization", "tv", "must be one of"
    yield "inner_solver", "newton", "must be one of"
    yield "init", "guess", "must be one of"


@pytest.mark.parametrize("name, value, words", list(_cases()),
                         ids=[f"{name}={value!r}" for name, value, _ in _cases()])
def test_every_bad_value_is_one_readable_line_naming_the_field(name, value, words):
    with pytest.raises(InputError) as error:
        ReconConfig(**{name: value})
    assert_readable(error, f"config: {name}", words, repr(value))


@pytest.mark.parametrize("values, words", [
    ({"inner_solver": "cg", "regularization": "wavelet"}, ["inner_solver 'cg'", "'l2'"]),
    ({"estimate_b1": True, "b1_file": "b1.h5"}, ["estimate_b1", "b1_file", "exclude"]),
    ({"scales": {"T1": 1.0}}, ["scales.T1", "R1, R2, M0, B1"]),
    ({"scales": {"R1": 0.0}}, ["scales.R1", "positive"]),
    ({"scales": {"M0": "big"}}, ["scales.M0", "positive"]),
    ({"scales": {"B1": True}}, ["scales.B1", "positive"]),
])
def test_rules_between_fields_and_manual_scales(values, words):
    with pytest.raises(InputError) as error:
        ReconConfig(**values)
    assert_readable(error, *words)


def test_limits_of_the_ranges_are_accepted():
    config = ReconConfig(alpha_min=0.0, reduction=1.0, kspace_taper=0.0, refine_step=0,
                         smoothing=0, edge_threshold=0.0, mask_threshold=0,
                         scales={"R1": 2, "R2": 0.5, "M0": 1.0, "B1": 3.0})
    assert config.reduction == 1.0 and config.refine_step == 0
    assert ReconConfig(kspace_taper=1.0, inner_solver="cg").solver == "cg"


def test_a_boolean_refine_step_is_refused_like_the_other_whole_numbers():
    with pytest.raises(InputError) as error:
        ReconConfig(refine_step=True)
    assert_readable(error, "config: refine_step")


def test_scales_that_are_not_a_table_are_an_input_error():
    with pytest.raises(InputError) as error:
        ReconConfig(scales=3)
    assert_readable(error, "scales")


@pytest.mark.parametrize("name, value", [("seed", -1), ("seed", "7"), ("estimate_b1", "false"),
                                         ("b1_file", 3)])
def test_unchecked_fields_are_validated_too(name, value):
    with pytest.raises(InputError) as error:
        ReconConfig(**{name: value})
    assert_readable(error, f"config: {name}")


@pytest.mark.parametrize("values, solver", [
    ({}, "cg"), ({"regularization": "wavelet"}, "fista"),
    ({"inner_solver": "fista"}, "fista"), ({"inner_solver": "cg"}, "cg"),
    ({"inner_solver": "fista", "regularization": "wavelet"}, "fista"),
])
def test_solver_resolves_auto_from_the_regularization(values, solver):
    assert ReconConfig(**values).solver == solver


def test_to_dict_round_trips():
    config = ReconConfig(steps=5, regularization="wavelet", scales={"R1": 2.0},
                         b1_file="b1.h5", t1_init=0.8, seed=7)
    values = config.to_dict()
    assert values["steps"] == 5 and values["scales"] == {"R1": 2.0}
    assert ReconConfig(**values) == config
    values["scales"]["R1"] = 9.0  # a plain copy: changing it does not reach the config
    assert config.scales == {"R1": 2.0}


# --- load_config ------------------------------------------------------------------------------

def _write(tmp_path, text, name="recon.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_no_file_and_no_overrides_give_the_defaults():
    assert load_config(None) == ReconConfig()
    assert load_config("", {}) == ReconConfig()


def test_the_reconstruct_table_is_read(tmp_path):
    path = _write(tmp_path, '[reconstruct]\nsteps = 6\nregularization = "wavelet"\n'
                            't1_init = 1.2\n[reconstruct.scales]\nR1 = 2.0\n')
    config = load_config(str(path))
    assert config == ReconConfig(steps=6, regularization="wavelet", t1_init=1.2,
                                 scales={"R1": 2.0})


def test_the_top_level_is_read_without_a_reconstruct_table(tmp_path):
    path = _write(tmp_path, 'steps = 4\nestimate_b1 = true\nalpha_min = 1e-6\n')
    assert load_config(path) == ReconConfig(steps=4, estimate_b1=True, alpha_min=1e-6)


def test_unknown_options_are_named_with_the_file(tmp_path):
    path = _write(tmp_path, '[reconstruct]\nstep = 3\ncoils_file = "c.h5"\nsteps = 2\n')
    with pytest.raises(InputError) as error:
        load_config(path)
    assert_readable(error, "unknown option", "coils_file, step", path=path)


def test_bad_toml_is_one_line_naming_the_file(tmp_path):
    path = _write(tmp_path, '[reconstruct]\nsteps = \n"unterminated\n')
    with pytest.raises(InputError) as error:
        load_config(path)
    assert_readable(error, "not valid TOML", path=path)


def test_a_missing_file_is_named(tmp_path):
    path = tmp_path / "absent.toml"
    with pytest.raises(InputError) as error:
        load_config(path)
    assert_readable(error, "no such config file", path=path)


def test_a_bad_value_in_the_file_names_the_field(tmp_path):
    path = _write(tmp_path, '[reconstruct]\nsteps = "many"\n')
    with pytest.raises(InputError) as error:
        load_config(path)
    assert_readable(error, f"{path}: steps", "whole number")


def test_a_bad_value_from_the_command_line_names_the_option(tmp_path):
    """'config: steps must be …' for --steps 0 pointed to a config file there was none of."""
    path = _write(tmp_path, '[reconstruct]\nsmoothing = 0.2\n')
    for config_file in (None, path):
        with pytest.raises(InputError) as error:
            load_config(config_file, {"steps": 0, "cg_tolerance": None}, command_line=True)
        assert str(error.value).startswith("--steps must be a whole number >= 1, got 0")
    with pytest.raises(InputError) as error:
        load_config(None, {"cg_tolerance": 2.0}, command_line=True)
    assert str(error.value).startswith("--cg-tolerance must lie in (0, 1)")
    with pytest.raises(InputError) as error:  # the watch service's merged values: as before
        load_config(None, {"kspace_taper": 2.0})
    assert str(error.value).startswith("config: kspace_taper must be in [0, 1]")


def test_overrides_win_and_none_overrides_are_ignored(tmp_path):
    path = _write(tmp_path, '[reconstruct]\nsteps = 6\nsmoothing = 0.2\nseed = 3\n')
    config = load_config(path, {"steps": 9, "smoothing": None, "b1_file": None,
                                "regularization": "wavelet"})
    assert config.steps == 9 and config.regularization == "wavelet"
    assert config.smoothing == 0.2 and config.seed == 3 and config.b1_file is None
    assert load_config(None, {"steps": 2, "t2_init": None}) == ReconConfig(steps=2)


def test_an_override_can_fix_a_conflict_only_it_resolves(tmp_path):
    """The file's values and the overrides are validated together, once."""
    path = _write(tmp_path, '[reconstruct]\ninner_solver = "cg"\n')
    with pytest.raises(InputError):
        load_config(path, {"regularization": "wavelet"})
    assert load_config(path, {"inner_solver": "auto", "regularization": "wavelet"}).solver \
        == "fista"


@pytest.mark.parametrize("value", [0, 1, 1.5, -1e-3, "1e-3"])
def test_cg_tolerance_lies_strictly_between_zero_and_one(value):
    with pytest.raises(InputError) as error:
        ReconConfig(cg_tolerance=value)
    assert_readable(error, "config: cg_tolerance", "(0, 1)")


@pytest.mark.parametrize("value", [1, 1.5, -1e-3, "1e-3", True])
def test_subspace_tolerance_lies_in_zero_to_one(value):
    with pytest.raises(InputError) as error:
        ReconConfig(subspace_tolerance=value)
    assert_readable(error, "config: subspace_tolerance", "[0, 1)")


def test_subspace_tolerance_zero_means_the_exact_normal():
    assert ReconConfig(subspace_tolerance=0).subspace_tolerance == 0
    assert ReconConfig().subspace_tolerance == 1e-3


# --- values a user mistypes (issue #12's bad-input campaign, December 24) ------------------

INF = float("inf")


@pytest.mark.parametrize("values, words", [
    ({"alpha0": INF}, ["config: alpha0", "positive number"]),
    ({"smoothing": INF}, ["config: smoothing", ">= 0"]),
    ({"t1_init": -INF}, ["config: t1_init"]),
    ({"scales": {"R1": INF}}, ["scales.R1", "positive"]),
    ({"mask_threshold": 5.0}, ["config: mask_threshold", "fraction", "[0, 1)"]),
    ({"refine_threshold": 1.0}, ["config: refine_threshold", "[0, 1)"]),
    ({"t1_init": 1e-9}, ["config: t1_init", "seconds", "[0.001, 20]"]),
    ({"t2_init": 100.0}, ["config: t2_init", "seconds"]),
    ({"slice_spins": 100_000_000}, ["config: slice_spins", "at most 1001"]),
])
def test_infinite_and_implausible_values_are_one_line_each(values, words):
    """inf passed as a number and ran to all-NaN maps marked converged; mask_threshold 5 was an
    IndexError, t1_init 1e-9 a CVODE failure after 25 s, slice_spins 1e8 a 2.9 TiB MemoryError."""
    with pytest.raises(InputError) as error:
        ReconConfig(**values)
    assert_readable(error, *words)


def test_the_limits_of_the_new_ranges_are_accepted():
    config = ReconConfig(t1_init=0.001, t2_init=20.0, slice_spins=1001, mask_threshold=0.99)
    assert config.slice_spins == 1001
    config = ReconConfig(steps=1000, first_inner=100_000, max_inner=100_000, alpha0=1e6,
                         reduction=1e3, rtol=1e-2, scales={"M0": 1e6, "R1": 1e-6})
    assert config.gauss_newton_steps == 1000
    assert ReconConfig(rtol=1e-14).rtol == 1e-14


@pytest.mark.parametrize("values, words", [
    ({"steps": 1_000_000}, ["config: steps", "at most 1000"]),
    ({"steps": 10 ** 23}, ["config: steps", "at most 1000"]),
    ({"max_inner": 10 ** 9}, ["config: max_inner", "at most 100000"]),
    ({"alpha0": 1e308}, ["config: alpha0", "at most 1e+06"]),
    ({"reduction": 1e200}, ["config: reduction", "at most 1000"]),
    ({"rtol": 1e5}, ["config: rtol", "at most 0.01"]),
    ({"rtol": 1e-300}, ["config: rtol", "at least 1e-14"]),
    ({"scales": {"M0": 1e30}}, ["config: scales.M0", "[1e-06, 1e+06]"]),
    ({"b1_file": ""}, ["config: b1_file is empty"]),
    ({"b0_file": " "}, ["config: b0_file is empty"]),
])
def test_values_that_overflow_or_never_end_mid_run_are_refused_first(values, words):
    """alpha0 1e308, rtol 1e5 or a scale of 1e30 gave 'tissue parameter r1 contains NaN' mid-run
    (a traceback), reduction 1e200 an OverflowError, --steps 1e6 no step line in two minutes and
    --steps 1e23 the kernel's OOM killer (the ETA's sum over every remaining step)."""
    with pytest.raises(InputError) as error:
        ReconConfig(**values)
    assert_readable(error, *words)


@pytest.mark.parametrize("text, words", [
    ("reconstruct = 5\n", ["[reconstruct] must be a table", "5"]),
    ("[reconstruct]\nsteps = 2\n[protocol]\ntr_s = 0.0045\n", ["[protocol]", "ignored",
                                                               "--protocol"]),
    ("[reconstruct]\nsteps = 2\n[reconstrct]\nsteps = 3\n", ["[reconstrct]", "ignored"]),
])
def test_a_config_file_of_other_shapes_is_refused_naming_it(tmp_path, text, words):
    """`reconstruct = 5` was a TypeError; other tables beside [reconstruct] were ignored."""
    path = _write(tmp_path, text)
    with pytest.raises(InputError) as error:
        load_config(str(path))
    assert_readable(error, *words, path=path)


def test_a_directory_given_as_the_config_file_is_named_as_one(tmp_path):
    """It was reported as 'no such config file'."""
    with pytest.raises(InputError) as error:
        load_config(str(tmp_path))
    assert_readable(error, "is a directory, not a config file", path=tmp_path)
