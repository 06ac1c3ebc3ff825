"""The plugin tutorials' example packages (``docs/plugins/examples/``), installed and run as a third party.

One fresh virtualenv (a module fixture) gets all five examples with ``pip install -e --no-deps
--no-build-isolation``. Nothing is downloaded or reinstalled: a ``.pth`` file in the new venv adds this
environment's site-packages as a site directory (so torch, pip, setuptools and the editable offenc-bench
are importable there, its own ``.pth`` files included). Then, each in a child process of that venv's
python: ``plugins --json`` lists every example under its own distribution, ``check-plugin`` passes each,
every example's ``suite.yaml`` (the one its tutorial shows) validates, and two tiny suites that name the
five plugins run to rows of ``OUT/report/leaderboard.md``. The tutorials' code blocks that start with a
file name are checked against that file, so the pages cannot drift from the packages.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs" / "plugins"
EXAMPLES = DOCS / "examples"
#: tutorial -> the example folder its file-named code blocks come from
TUTORIALS = {"encoder.md": "tiny-encoder", "pretraining-scheme.md": "tiny-scheme", "head.md": "tiny-head",
             "env.md": "tiny-env", "algorithm.md": "tiny-algorithm"}
#: example folder -> (distribution, plugin name, kind, check-plugin --set options)
PACKAGES = {
    "tiny-encoder": ("tiny-encoder", "tiny", "encoder", ["channels=8"]),
    "tiny-scheme": ("tiny-scheme", "tinyae", "encoder", ["channels=8"]),
    "tiny-head": ("tiny-head", "max1d_s", "head", []),
    "tiny-env": ("tiny-env", "lanestrip", "env", []),
    "tiny-algorithm": ("tiny-algorithm", "reinforce", "algorithm", ["steps_per_update=8"]),
}
#: Seconds any one child process may take (a tiny suite takes ~15 s on 2 busy cores).
TIMEOUT = 240

# Two suites name all five: the env is one per suite, so the example env gets a suite of its own.
HIGHWAY_SUITE = """\
suite: examples-highway
routes: {file: routes_training.xml, ids: ["31"]}
env: {name: highway, options: {image_size: 32}}
episode: {max_steps: 10}
corpus: {dir: videos, hours: 0.005, image_size: 32, video_seconds: 6}
encoders:
  - {name: tiny, options: {channels: 8}}
  - {name: tinyae, options: {channels: 8}, pretrain: {data: videos, steps: 4, batch_size: 4, num_workers: 0}}
heads: [max1d_s]
algorithm: {name: reinforce, options: {steps_per_update: 8}}
seeds: [0]
num_envs: 2
budget: {episodes: 1}
evaluation: {max_steps: 20}
"""
LANESTRIP_SUITE = """\
suite: examples-lanestrip
routes: {file: routes_training.xml, ids: ["31", "46"]}
env: {name: lanestrip, options: {image_size: 32}}
episode: {max_steps: 10}
encoders:
  - {name: random, options: {width: 8}}
heads: [avg1d_s]
algorithm: {name: ppo, options: {num_steps_per_env: 8, tensorboard: false}}
seeds: [0]
num_envs: 2
budget: {episodes: 1}
evaluation: {max_steps: 20}
"""


def _child_env() -> dict[str, str]:
    """This environment minus anything that would change which plugins load, plus what every child needs."""
    dropped = ("OFFENC_BENCH_PLUGINS", "PYTHONPATH", "PYTHONHOME")
    env = {k: v for k, v in os.environ.items() if k not in dropped}
    return {**env, "OMP_NUM_THREADS": "1", "GIT_PYTHON_REFRESH": "quiet", "SDL_VIDEODRIVER": "offscreen",
            "PIP_DISABLE_PIP_VERSION_CHECK": "1", "PIP_NO_INDEX": "1", "COLUMNS": "200"}


def _run(args: list[str | Path], cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([str(a) for a in args], cwd=cwd, env=_child_env(), capture_output=True, text=True,
                          timeout=TIMEOUT, check=False)


class Venv:
    """A fresh virtualenv that sees this environment's packages and has the five examples installed."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.python = root / "venv" / "bin" / "python"
        # Installed from a copy, so no build output or pycache lands in docs/.
        self.examples = root / "examples"
        shutil.copytree(EXAMPLES, self.examples, ignore=shutil.ignore_patterns(
            "__pycache__", "*.egg-info", "build", "runs", "videos"))

    def create(self) -> None:
        done = _run([sys.executable, "-m", "venv", "--without-pip", self.root / "venv"])
        assert done.returncode == 0, done.stderr
        site_dir = _run([self.python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"])
        assert site_dir.returncode == 0, site_dir.stderr
        main_site = sysconfig.get_paths()["purelib"]  # the running interpreter's (the test environment's)
        # An `import` line in a .pth runs at start-up; addsitedir also runs main_site's own .pth files.
        Path(site_dir.stdout.strip(), "_offenc_bench_main.pth").write_text(
            f"import site; site.addsitedir({main_site!r})\n")

    def offenc_bench(self, *args: str | Path, cwd: Path | None = None) -> subprocess.CompletedProcess:
        """``python -m offenc_bench ARGS`` in the venv."""
        return _run([self.python, "-m", "offenc_bench", *args], cwd=cwd)

    def offenc_bench_calls(self, calls: list[tuple[list[str], Path]]) -> list[subprocess.CompletedProcess]:
        """Several ``offenc-bench`` command lines (args, folder) in one child process of the venv: its
        ``main`` called for each in turn (what ``python -m offenc_bench`` runs), one import instead of many."""
        done = _run([self.python, "-c", MANY_CALLS, json.dumps([([str(a) for a in args], str(cwd)) for args, cwd in calls])])
        assert done.returncode == 0, done.stdout + done.stderr
        return [subprocess.CompletedProcess(args, r["code"], r["stdout"], r["stderr"])
                for (args, _), r in zip(calls, json.loads(done.stdout.splitlines()[-1]), strict=True)]


#: What :meth:`Venv.offenc_bench_calls` runs in the venv's interpreter.
MANY_CALLS = """
import contextlib, io, json, os, sys
from offenc_bench.cli import main
results = []
for args, cwd in json.loads(sys.argv[1]):
    out, err = io.StringIO(), io.StringIO()
    os.chdir(cwd)
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(args)
        except SystemExit as exit:
            code = exit.code
    results.append({"code": code, "stdout": out.getvalue(), "stderr": err.getvalue()})
print(json.dumps(results))
"""


@pytest.fixture(scope="module")
def venv(tmp_path_factory) -> Venv:
    env = Venv(tmp_path_factory.mktemp("plugin-examples"))
    env.create()
    editable = [arg for folder in PACKAGES for arg in ("-e", env.examples / folder)]
    done = _run([env.python, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "-q", *editable])
    assert done.returncode == 0, done.stdout + done.stderr
    return env


def test_the_examples_are_installed_into_the_fresh_venv_only(venv):
    outside = _run([sys.executable, "-c", "import tiny_encoder"])
    assert outside.returncode != 0, ("the examples are installed in the test's own environment too, so the "
                                     "fresh venv would see each twice; pip uninstall them there")
    done = venv.offenc_bench("plugins", "--json")
    assert done.returncode == 0, done.stderr
    listing = json.loads(done.stdout)
    assert listing["failed"] == [] and listing["conflicts"] == []
    found = {(p["kind"], p["name"]): p["distribution"] for p in listing["plugins"]}
    for distribution, name, kind, _ in PACKAGES.values():
        assert found.get((kind, name)) == distribution, (kind, name, found.get((kind, name)))
    assert found[("algorithm", "ppo")] == "offenc-bench"  # the built-ins still load beside them


@pytest.fixture(scope="module")
def checked(venv) -> dict[tuple[str, str], subprocess.CompletedProcess]:
    """``check-plugin`` and ``validate`` of every example, run in one child process of the venv."""
    calls = []
    for folder, (_, name, _, options) in PACKAGES.items():
        calls.append((("check", folder), ["check-plugin", name, *(arg for o in options for arg in ("--set", o))],
                      venv.root))
        suite = venv.examples / folder / "suite.yaml"
        calls.append((("validate", folder), ["validate", str(suite)], suite.parent))
    done = venv.offenc_bench_calls([(args, cwd) for _, args, cwd in calls])
    return {key: result for (key, _, _), result in zip(calls, done, strict=True)}


@pytest.mark.parametrize("folder", list(PACKAGES))
def test_each_example_passes_check_plugin(checked, folder):
    _, name, kind, options = PACKAGES[folder]
    done = checked[("check", folder)]
    output = done.stdout + done.stderr
    assert done.returncode == 0, output
    assert f"PASS {kind} {name}: keeps the {kind} contract" in output and "FAIL" not in output, output


@pytest.mark.parametrize("folder", list(PACKAGES))
def test_each_tutorial_suite_validates(checked, folder):
    done = checked[("validate", folder)]
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"valid suite '{folder}'" in done.stdout, done.stdout


def _leaderboard_rows(path: Path) -> set[tuple[str, str]]:
    """(encoder, head) of every row of the first table of a leaderboard.md."""
    lines = path.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| encoder | head |"))
    rows = []
    for line in lines[start + 2:]:  # after the header and its |---| line
        if not line.startswith("|"):
            break
        rows.append(tuple(cell.strip() for cell in line.strip("|").split("|")[:2]))
    return set(rows)


def _results(out: Path, suite: str) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((out / suite).glob("*/result.json"))]


@pytest.mark.slow
def test_a_highway_suite_with_the_example_encoders_head_and_algorithm_runs_to_rows(venv, tmp_path):
    (tmp_path / "suite.yaml").write_text(HIGHWAY_SUITE)
    done = venv.offenc_bench("run", "suite.yaml", "--out", "out", cwd=tmp_path)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    out = tmp_path / "out"
    rows = _leaderboard_rows(out / "report" / "leaderboard.md")
    assert rows == {("tiny", "max1d_s"), ("tinyae", "max1d_s")}
    results = _results(out, "examples-highway")
    assert len(results) == 2 and {r["algorithm"] for r in results} == {"reinforce"}
    assert all(r["episodes"] and r["env_steps"] > 0 and r["records"] for r in results)
    pretrained = next(r for r in results if r["encoder"] == "tinyae")
    assert pretrained["provenance"]["encoder_checkpoint"].startswith("tinyae-")  # trained by the shared loop
    assert list((out / "checkpoints").glob("tinyae-*.pt"))


def test_a_suite_on_the_example_env_runs_to_a_row(venv, tmp_path):
    (tmp_path / "suite.yaml").write_text(LANESTRIP_SUITE)
    done = venv.offenc_bench("run", "suite.yaml", "--out", "out", cwd=tmp_path)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    out = tmp_path / "out"
    assert _leaderboard_rows(out / "report" / "leaderboard.md") == {("random", "avg1d_s")}
    [result] = _results(out, "examples-lanestrip")
    assert result["env"] == "lanestrip" and result["episodes"]
    # the evaluation drove both routes from their start, one CARLA-style record each
    assert sorted(r["route_id"] for r in result["records"]) == ["RouteScenario_31", "RouteScenario_46"]


@pytest.mark.parametrize("tutorial", list(TUTORIALS))
def test_the_tutorials_show_the_example_files_as_they_are(tutorial):
    folder = EXAMPLES / TUTORIALS[tutorial]
    blocks = re.findall(r"```(?:python|toml|yaml)\n# ([\w./-]+\.(?:py|toml|yaml))\n(.*?)```",
                        (DOCS / tutorial).read_text(), flags=re.DOTALL)
    shown = {name for name, _ in blocks}
    assert {"pyproject.toml", "suite.yaml"} <= shown, shown  # every tutorial shows both files
    assert any(name.endswith("plugin.py") for name in shown), shown
    for name, text in blocks:
        source = (folder / name).read_text()
        if name in ("pyproject.toml", "suite.yaml"):  # shown whole
            assert text == source, f"{tutorial}: its {name} block differs from {folder / name}"
        else:  # plugin code is shown in parts
            assert text in source, f"{tutorial}: a {name} block is not a part of {folder / name}"
