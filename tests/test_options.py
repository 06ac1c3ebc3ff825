"""The one option validator (``offenc_bench.options``) and its one wording, in every built-in plugin."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from offenc_bench.options import (
    choice_option,
    flag_option,
    int_option,
    number_option,
    text_option,
    unknown_option,
    validate_options,
)
from offenc_bench.plugins import get_registry

TABLE = {
    "width": int_option(8, 1),
    "size": int_option(64, 16, 512),
    "kernel": int_option(1, 1, odd=True, note="(1 or 3)"),
    "momentum": number_option(0.99, 0, 1),
    "temperature": number_option(0.1, above=0),
    "beta": number_option(0.02, 0),
    "clip": number_option(None, above=0, nullable=True),
    "symmetric": flag_option(True),
    "norm": choice_option("batch", ("batch", "group")),
    "device": text_option(None, nullable=True),
}


def test_defaults_fill_in_and_layer_below_the_given_options():
    resolved = validate_options("demo", TABLE, {"width": 16}, defaults={"width": 4, "norm": "group"})
    assert resolved["width"] == 16 and resolved["norm"] == "group" and resolved["momentum"] == 0.99
    assert list(resolved) == list(TABLE)  # table order, every option


@pytest.mark.parametrize(("name", "value", "message"), [
    ("width", 0, "demo option 'width' must be a positive integer, got 0"),
    ("width", 2.5, "demo option 'width' must be a positive integer, got 2.5"),
    ("width", True, "demo option 'width' must be a positive integer, got True"),  # a bool is never a size
    ("size", 8, "demo option 'size' must be an integer in [16, 512], got 8"),
    ("kernel", 2, "demo option 'kernel' must be a positive odd integer (1 or 3), got 2"),
    ("momentum", 1.5, "demo option 'momentum' must be a number in [0, 1], got 1.5"),
    ("momentum", math.nan, "demo option 'momentum' must be a number in [0, 1], got nan"),
    ("temperature", 0, "demo option 'temperature' must be a positive number, got 0"),
    ("temperature", math.inf, "demo option 'temperature' must be a positive number, got inf"),
    ("beta", -0.1, "demo option 'beta' must be a number >= 0, got -0.1"),
    ("beta", "0.1", "demo option 'beta' must be a number >= 0, got '0.1'"),
    ("clip", -1, "demo option 'clip' must be a positive number or null, got -1"),
    ("symmetric", 1, "demo option 'symmetric' must be true or false, got 1"),
    ("norm", "layer", "demo option 'norm' must be one of 'batch', 'group', got 'layer'"),
    ("device", 3, "demo option 'device' must be a string or null, got 3"),
])
def test_a_bad_value_names_the_option_what_it_allows_and_what_it_got(name, value, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        validate_options("demo", TABLE, {name: value})


def test_an_unknown_name_suggests_the_closest_and_lists_the_rest():
    with pytest.raises(ValueError, match=r"^unknown demo option 'widht'; did you mean 'width'\? \(allowed: width, size,"):
        validate_options("demo", TABLE, {"widht": 8})
    assert unknown_option("demo", "zzz", ["a", "b"]) == "unknown demo option 'zzz' (allowed: a, b)"


def test_accepted_values_come_back_as_plain_python_types():
    resolved = validate_options("demo", TABLE, {"width": 2.0, "size": np.int64(32), "momentum": np.float32(0.5),
                                                "beta": 1, "clip": None, "symmetric": np.bool_(False)})
    assert resolved["width"] == 2 and type(resolved["width"]) is int
    assert type(resolved["size"]) is int and type(resolved["momentum"]) is float
    assert resolved["beta"] == 1.0 and type(resolved["beta"]) is float
    assert resolved["clip"] is None and resolved["symmetric"] is False


def test_a_choice_compares_type_as_well_as_value():
    table = {"mode": choice_option(1, (1, 2))}
    with pytest.raises(ValueError, match="must be one of 1, 2, got '1'"):
        validate_options("demo", table, {"mode": "1"})
    with pytest.raises(ValueError, match="must be one of 1, 2, got True"):
        validate_options("demo", table, {"mode": True})


# -- every built-in plugin speaks the same two sentences ------------------------------------------------------

UNKNOWN = re.compile(r"^unknown (?P<owner>[\w ']+) option 'zz_no_such_option' \(allowed: ")
BAD = re.compile(r"^(?P<owner>[\w ']+) option '(?P<name>\w+)' must be .+, got ")


def _error(call) -> str:
    with pytest.raises(ValueError) as err:
        call()
    return str(err.value)


@pytest.mark.parametrize(("name", "bad"), [
    ("random", {"width": 0}), ("e2e", {"norm": "layer"}), ("moco", {"width": -1}), ("byol", {"proj_dim": 0}),
    ("vae", {"maxpool": "no"}), ("dpc", {"gru_kernel": 2}), ("yolopv2", {"seed": "x"}), ("onnx", {"threads": 0}),
])
def test_every_encoder_refuses_options_in_the_one_wording(name, bad):
    spec = get_registry().get("encoder", name)
    assert UNKNOWN.match(_error(lambda: spec.build(zz_no_such_option=1, **({"path": "x"} if name == "onnx" else {}))))
    assert BAD.match(_error(lambda: spec.build(**bad))), _error(lambda: spec.build(**bad))


@pytest.mark.parametrize(("name", "bad"), [
    ("moco", {"temperature": 0}), ("byol", {"momentum": 2}), ("vae", {"reduction": "sum"}),
    ("dpc", {"temperature": -1}), ("yolopv2", {"neck_channels": 1}),
])
def test_every_pretraining_scheme_refuses_options_in_the_one_wording(name, bad):
    from offenc_bench.pretrain.config import resolve_scheme_options

    spec = get_registry().get("encoder", name)
    module = __import__(spec.build.__module__, fromlist=["resolve_scheme_options"])
    assert UNKNOWN.match(_error(lambda: resolve_scheme_options(spec, {"zz_no_such_option": 1})))
    assert BAD.match(_error(lambda: module.resolve_scheme_options(bad)))


@pytest.mark.parametrize(("name", "bad"), [("highway", {"lanes": 0}), ("bullet", {"fov": 1}), ("carla", {"port": 0})])
def test_every_env_refuses_options_in_the_one_wording(name, bad):
    module = __import__(f"offenc_bench_plugins.envs.{name}", fromlist=["resolve_options"])
    assert UNKNOWN.match(_error(lambda: module.resolve_options({"zz_no_such_option": 1})))
    assert BAD.match(_error(lambda: module.resolve_options(bad)))


def test_the_algorithm_refuses_options_in_the_one_wording():
    spec = get_registry().get("algorithm", "ppo")
    assert UNKNOWN.match(_error(lambda: spec.validate({"zz_no_such_option": 1})))
    assert BAD.match(_error(lambda: spec.validate({"gamma": 2})))
