"""Suite loading: schema, overrides, matrix expansion and the error for every kind of bad input."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from offenc_bench.cli import main
from offenc_bench.plugins import get_registry
from offenc_bench.run.identity import run_id
from offenc_bench.suite.errors import SuiteError
from offenc_bench.suite.overrides import apply_overrides, parse_overrides
from offenc_bench.suite.load import load_suite

REPO = Path(__file__).resolve().parents[1]

TINY = textwrap.dedent(
    """\
    suite: tiny
    description: test suite
    routes:
      file: routes_training.xml
      ids: [31, "35"]
    env:
      name: highway
      options: {image_size: 32}
    episode:
      max_steps: 50
      reward: {lane_invasion: -2.0, collision: -30.0}
    encoders:
      - random
      - {name: e2e, options: {width: 8}}
    heads: [avg1d_s, pro1d_s]
    algorithm:
      name: ppo
      options: {learning_rate: 0.001}
    seeds: [0, 1]
    num_envs: 2
    budget: {episodes: 4}
    """
)


def write(tmp_path: Path, text: str, name: str = "suite.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def error_of(path: Path, overrides=(), registry=True) -> str:
    with pytest.raises(SuiteError) as err:
        load_suite(path, overrides, get_registry() if registry else None)
    return str(err.value)


def test_matrix_expands_encoders_by_heads_by_seeds(tmp_path):
    suite = load_suite(write(tmp_path, TINY), registry=get_registry())
    runs = suite.runs()
    assert len(runs) == 2 * 2 * 2
    assert [(r.encoder.name, r.head.name, r.seed) for r in runs[:3]] == [
        ("random", "avg1d_s", 0), ("random", "avg1d_s", 1), ("random", "pro1d_s", 0)]
    assert [r.route_id for r in runs[0].routes] == ["31", "35"]
    assert runs[0].algorithm_options["learning_rate"] == 0.001
    # algorithm defaults are resolved into every run
    assert set(get_registry().get("algorithm", "ppo").defaults) <= set(runs[0].algorithm_options)
    assert len({run_id(r) for r in runs}) == len(runs)


def test_run_ids_are_stable_and_change_with_the_config(tmp_path):
    path = write(tmp_path, TINY)
    first = [run_id(r) for r in load_suite(path).runs()]
    again = [run_id(r) for r in load_suite(path).runs()]
    changed = [run_id(r) for r in load_suite(path, ["budget.episodes=5"]).runs()]
    assert first == again
    assert not set(first) & set(changed)


def test_overrides_set_nested_keys_list_items_and_yaml_values():
    data = {"encoders": ["random"], "budget": {"episodes": 3}}
    out = apply_overrides(data, parse_overrides(["budget.episodes=7", "encoders.0.options.width=8",
                                                 "seeds=[1, 2]"]))
    assert out == {"encoders": [{"name": "random", "options": {"width": 8}}], "budget": {"episodes": 7},
                   "seeds": [1, 2]}
    assert data == {"encoders": ["random"], "budget": {"episodes": 3}}  # the input is not mutated
    # exponent floats without a dot are floats (YAML 1.2), not PyYAML's strings
    assert parse_overrides(["algorithm.options.learning_rate=3e-4"]) == [
        (["algorithm", "options", "learning_rate"], 3e-4)]


@pytest.mark.parametrize(
    ("override", "expected"),
    [("budget", "expected dotted.key=value"), ("encoders.5.name=x", "use an index 0..1"),
     ("description.x=1", "'description' is a str"), ("seeds=[1", "not valid YAML")],
)
def test_bad_overrides_say_what_to_write(tmp_path, override, expected):
    assert expected in error_of(write(tmp_path, TINY), [override])


def test_unknown_key_names_file_line_and_allowed_keys(tmp_path):
    message = error_of(write(tmp_path, TINY.replace("num_envs: 2", "num_envz: 2")))
    assert "suite.yaml:20" in message and "num_envz" in message and "allowed here:" in message
    assert "num_envs" in message


def test_unknown_nested_key_lists_that_sections_keys(tmp_path):
    message = error_of(write(tmp_path, TINY.replace("max_steps: 50", "max_step: 50")))
    assert "episode.max_step" in message and "max_steps, reward" in message and "suite.yaml:10" in message


def test_wrong_type_names_the_field(tmp_path):
    message = error_of(write(tmp_path, TINY.replace("num_envs: 2", "num_envs: many")))
    assert "num_envs" in message and "suite.yaml:20" in message and "'many'" in message


def test_unknown_plugin_lists_available_and_suggests(tmp_path):
    message = error_of(write(tmp_path, TINY.replace("- random", "- randm")))
    assert "encoders[0]" in message and "did you mean 'random'" in message and "e2e" in message
    assert "suite.yaml:13" in message


def test_unknown_algorithm_option_suggests_the_closest(tmp_path):
    message = error_of(write(tmp_path, TINY.replace("learning_rate", "learning_rat")))
    assert "algorithm.options.learning_rat" in message and "did you mean 'learning_rate'" in message


def test_route_id_not_in_file_lists_the_ids_it_has(tmp_path):
    message = error_of(write(tmp_path, TINY.replace('"35"', '"999"')))
    assert "routes.ids[1]" in message and "'999'" in message and "31, " in message


def test_missing_route_file_and_unreadable_suite(tmp_path):
    assert "not found" in error_of(write(tmp_path, TINY.replace("routes_training.xml", "nope.xml")))
    assert "cannot read suite file" in error_of(tmp_path / "missing.yaml")
    bad_xml = write(tmp_path, "<routes><oops></routes>", "bad.xml")
    assert "not valid XML" in error_of(write(tmp_path, TINY.replace("routes_training.xml", str(bad_xml))))


def test_missing_budget_and_invalid_yaml(tmp_path):
    assert "budget: required field is missing" in error_of(
        write(tmp_path, TINY.replace("budget: {episodes: 4}", "")), registry=False)
    assert "not valid YAML" in error_of(write(tmp_path, "suite: [unclosed"))


def test_cli_exits_2_with_message_and_no_traceback(tmp_path):
    path = write(tmp_path, TINY.replace("- random", "- randm"))
    proc = subprocess.run([sys.executable, "-m", "offenc_bench.cli", "run", str(path), "--out", str(tmp_path)],
                          capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert proc.returncode == 2
    assert "did you mean 'random'" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "tiny").exists()  # no work started


def test_cli_bad_set_and_bad_option_exit_2(tmp_path, capsys):
    path = write(tmp_path, TINY)
    assert main(["validate", str(path), "--set", "nonsense"]) == 2
    assert "expected dotted.key=value" in capsys.readouterr().err
    # an encoder option the plugin rejects is caught by validation, before any run starts
    assert main(["validate", str(path), "--set", "encoders.1.options.width=-3"]) == 2
    err = capsys.readouterr().err
    assert "encoders[1]" in err and "width" in err


def test_bad_algorithm_option_value_is_caught_before_any_run(tmp_path, capsys):
    assert main(["validate", str(write(tmp_path, TINY)), "--set", "algorithm.options.gamma=1.5"]) == 2
    err = capsys.readouterr().err
    assert "algorithm.options" in err and "'gamma' must be a number in [0, 1]" in err


def test_validate_reports_the_matrix_and_shapes(tmp_path, capsys):
    assert main(["validate", str(write(tmp_path, TINY))]) == 0
    out = capsys.readouterr().out
    assert "8 runs" in out and "encoder random: fmap" in out


SHIPPED = sorted(p.name for p in (REPO / "suites").glob("*.yaml"))


def test_every_suite_file_is_tested():
    assert {"quick.yaml", "paper.yaml", "paper-cpu.yaml", "encoder-board.yaml", "head-board.yaml",
            "budget.yaml", "budget-highway.yaml"} <= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_suites_are_valid(name):
    suite = load_suite(REPO / "suites" / name, registry=get_registry())
    runs = suite.runs()
    assert runs and len({(r.encoder.name, r.head.name, r.seed) for r in runs}) == len(runs)
    # every shipped suite carries the state control that the validity rule needs
    assert any(r.control and r.encoder.name == "state" for r in runs)


HEAD_OPTIONS = TINY.replace("options: {learning_rate: 0.001}", """options: {learning_rate: 0.001}
  head_options:
    - {heads: "pro1d_*", options: {learning_rate: 0.0003}}""")


def test_head_options_set_algorithm_options_for_matching_heads_only(tmp_path):
    plain = {(r.encoder.name, r.head.name, r.seed): r for r in load_suite(write(tmp_path, TINY)).runs()}
    runs = load_suite(write(tmp_path, HEAD_OPTIONS, "heads.yaml"), registry=get_registry()).runs()
    rates = {(r.head.name, r.run_algorithm_options["learning_rate"]) for r in runs}
    assert rates == {("avg1d_s", 0.001), ("pro1d_s", 0.0003)}
    pro1d = next(r for r in runs if r.head.name == "pro1d_s")
    assert pro1d.run_algorithm_options["num_learning_epochs"] == 3  # defaults still resolved under the rule
    assert pro1d.algorithm_options["learning_rate"] == 0.001  # the suite's own options stay as written
    # the runs of other heads keep their ids; the matching heads' runs are new runs
    for run in load_suite(write(tmp_path, HEAD_OPTIONS, "heads.yaml")).runs():
        same = run_id(run) == run_id(plain[(run.encoder.name, run.head.name, run.seed)])
        assert same == (run.head.name == "avg1d_s")


def test_head_options_keep_the_runs_one_experiment_for_the_report(tmp_path):
    from offenc_bench.report.load import _variant, suite_fingerprint

    runs = load_suite(write(tmp_path, HEAD_OPTIONS), registry=get_registry()).runs()
    configs = {r.head.name: r.resolved_config() for r in runs}
    # the rule travels as part of the head's entry, beside the suite's options, not merged into them
    assert configs["pro1d_s"]["head_algorithm_options"] == {"learning_rate": 0.0003}
    assert "head_algorithm_options" not in configs["avg1d_s"]
    assert configs["pro1d_s"]["algorithm"] == configs["avg1d_s"]["algorithm"]
    assert suite_fingerprint({"config": configs["pro1d_s"]}) == suite_fingerprint({"config": configs["avg1d_s"]})
    # the same head under another rule is another variant of the head, never merged with this one
    other = load_suite(write(tmp_path, HEAD_OPTIONS.replace("0.0003", "0.0001"), "other.yaml")).runs()
    other_pro1d = next(r for r in other if r.head.name == "pro1d_s").resolved_config()
    assert _variant(other_pro1d, "head") != _variant(configs["pro1d_s"], "head")


def test_head_options_rules_apply_in_order_and_reach_control_heads(tmp_path):
    text = HEAD_OPTIONS.replace("heads: [avg1d_s, pro1d_s]", "heads: [avg1d_s, pro1d_s]\ncontrols: [{encoder: state, head: fc_xl}]")
    text = text.replace('options: {learning_rate: 0.0003}}', 'options: {learning_rate: 0.0003}}\n'
                        '    - {heads: "*_xl", options: {learning_rate: 0.0001, gamma: 0.95}}\n'
                        '    - {heads: "fc_*", options: {gamma: 0.99}}')
    runs = load_suite(write(tmp_path, text), registry=get_registry()).runs()
    control = next(r for r in runs if r.control)
    options = control.run_algorithm_options
    assert (options["learning_rate"], options["gamma"]) == (0.0001, 0.99)


@pytest.mark.parametrize("rule, expected", [
    ('{heads: "avg2d_*", options: {learning_rate: 0.1}}',
     "algorithm.head_options[0].heads: 'avg2d_*' matches no head of this suite (heads: avg1d_s, pro1d_s)"),
    ('{heads: "pro1d_*", options: {learning_rat: 0.1}}',
     "algorithm.head_options[0].options.learning_rat: unknown ppo option"),
    ('{heads: "pro1d_*", options: {}}', "algorithm.head_options[0].options"),
])
def test_bad_head_options_name_the_rule(tmp_path, rule, expected):
    text = HEAD_OPTIONS.replace('{heads: "pro1d_*", options: {learning_rate: 0.0003}}', rule)
    message = error_of(write(tmp_path, text))
    assert expected in message and "suite.yaml:" in message


def test_heads_changed_by_set_name_the_set_and_the_override_that_drops_the_rules(tmp_path):
    path = write(tmp_path, HEAD_OPTIONS)
    message = error_of(path, ["heads=[avg1d_s]"])
    assert "'pro1d_*' matches no head of this suite (heads: avg1d_s)" in message
    assert "changed by --set heads" in message and "--set algorithm.head_options=[]" in message
    assert load_suite(path, ["heads=[avg1d_s]", "algorithm.head_options=[]"], get_registry()).runs()


def test_bad_head_options_value_is_caught_before_any_run(tmp_path, capsys):
    text = HEAD_OPTIONS.replace("{learning_rate: 0.0003}", "{gamma: 1.5}")
    assert main(["validate", str(write(tmp_path, text))]) == 2
    err = capsys.readouterr().err
    assert "algorithm.head_options[0].options: for head 'pro1d_s'" in err and "'gamma' must be a number in [0, 1]" in err


def test_a_bad_value_is_blamed_on_the_rule_that_sets_it(tmp_path, capsys):
    # the first run's head matches both rules; the suite's own options are fine, the second rule is not
    text = HEAD_OPTIONS.replace("heads: [avg1d_s, pro1d_s]", "heads: [pro1d_s, avg1d_s]").replace(
        '{heads: "pro1d_*", options: {learning_rate: 0.0003}}',
        '{heads: "pro1d_*", options: {learning_rate: 0.0003}}\n    - {heads: "*_s", options: {gamma: 1.5}}')
    assert main(["validate", str(write(tmp_path, text))]) == 2
    err = capsys.readouterr().err
    assert "algorithm.head_options[1].options: for head 'pro1d_s'" in err and "'gamma'" in err
    # and a bad suite-level value is the suite's, even where the first run's head has a rule
    text = HEAD_OPTIONS.replace("heads: [avg1d_s, pro1d_s]", "heads: [pro1d_s, avg1d_s]").replace(
        "options: {learning_rate: 0.001}", "options: {learning_rate: 0.001, gamma: 1.5}")
    assert main(["validate", str(write(tmp_path, text, "second.yaml"))]) == 2
    err = capsys.readouterr().err
    assert "algorithm.options:" in err and "head_options" not in err
