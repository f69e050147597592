"""One configuration path: dataclass defaults, then the --config file, then only the flags a
user typed (services/upconfig.py, services/runtime/config.py), and darc's input errors."""

import subprocess
import sys
from pathlib import Path

import pytest

from services.launcher import up_namespace
from services.runtime.config import ConfigError
from services.upconfig import resolve

ROOT = Path(__file__).resolve().parents[1]
EPISODE = ("sampler", "predictor", "planner", "simulator")


def darc(*argv, timeout=120):
    return subprocess.run([sys.executable, "-m", "darc", *argv], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)


def toml(tmp_path, text: str) -> str:
    f = tmp_path / "c.toml"
    f.write_text(text)
    return str(f)


def test_file_overrides_defaults_and_typed_flags_override_the_file(tmp_path):
    f = toml(tmp_path, '[planner]\nmethod = "NPO-HU"\nH = 4\n[sampler]\ngenerator = "nullspace"\n')
    c = resolve(up_namespace(config=f), EPISODE)
    assert (c["planner"].method, c["planner"].H, c["sampler"].generator) == ("NPO-HU", 4, "nullspace")
    c = resolve(up_namespace(config=f, method="PO-HU"), EPISODE)
    assert (c["planner"].method, c["planner"].H) == ("PO-HU", 4)  # the flag wins, the file's H stays
    d = resolve(up_namespace(), EPISODE)
    assert (d["planner"].method, d["planner"].H, d["sampler"].generator) == ("PO-HU", 8, "cvae")


def test_episode_table_sets_every_service_and_conflicts_are_errors(tmp_path):
    c = resolve(up_namespace(config=toml(tmp_path, '[episode]\nscenario = "B"\nseed = 7\nsteps = 40\n')), EPISODE)
    assert c["simulator"].scenario == c["predictor"].scenario == "B"
    assert c["simulator"].seed == c["planner"].seed == 7
    assert c["simulator"].steps == c["predictor"].steps == 40
    with pytest.raises(ConfigError, match=r"scenario: the services of one episode must agree.*\[simulator\] scenario"):
        resolve(up_namespace(config=toml(tmp_path, '[simulator]\nscenario = "B"\n')), EPISODE)


def test_derived_values_apply_only_where_nobody_set_them(tmp_path):
    c = resolve(up_namespace(backend="lstm"), EPISODE)
    assert c["planner"].drift == "mean" and c["planner"].sampler_timeout == 30.0
    assert set(c["simulator"].wait_for) == {"sampler", "predictor", "planner"}
    assert c["simulator"].report_wait == 5.0  # darc up's session may join late; on its own: 0
    assert resolve(up_namespace(config=toml(tmp_path, "[simulator]\nreport_wait = 0.0\n")), EPISODE)["simulator"].report_wait == 0
    c = resolve(up_namespace(backend="lstm", drift="add", clock="realtime"), EPISODE)
    assert c["planner"].drift == "add" and c["planner"].forecast_timeout == 0.05 and c["planner"].sampler_timeout == 0.1
    c = resolve(up_namespace(clock="realtime", rate=100.0), EPISODE)  # forecast: half the period; a draw: one
    assert c["planner"].forecast_timeout == 0.005 and c["planner"].sampler_timeout == 0.01
    assert c["planner"].candidate_wait == 0.0025
    f = toml(tmp_path, "[planner]\nsampler_timeout = 5.0\n")
    assert resolve(up_namespace(config=f), EPISODE)["planner"].sampler_timeout == 5.0


def test_embedded_file_is_the_default_run():
    a = resolve(up_namespace(config=str(ROOT / "deploy" / "embedded.toml")), EPISODE)
    b = resolve(up_namespace(), EPISODE)
    assert a == b


@pytest.mark.parametrize("text, where", [
    ('[planner]\nH = 0\n', "[planner] H: expected an integer >= 1"),
    ('[planner]\nmethod = "PO-HUU"\n', "[planner] method: expected one of"),
    ('[predictor]\nbackend = "lsmt"\n', "[predictor] backend: expected one of"),
    ('[simulator]\nsteps = 0\n', "steps: expected an integer >= 1"),
    ('[planner]\nmetod = "NPO-HU"\n', "unexpected key(s) ['metod']"),
    ('[plannr]\nmethod = "NPO-HU"\n', "expected tables among"),
    ('[planner\n', "expected TOML but found a syntax error"),
])
def test_bad_file_entries_name_the_entry(tmp_path, text, where):
    with pytest.raises(ConfigError) as e:
        resolve(up_namespace(config=toml(tmp_path, text)), EPISODE)
    assert where in str(e.value)


@pytest.mark.parametrize("argv, flag", [
    (["--method", "PO-HUU"], "--method"), (["--backend", "lsmt"], "--backend"), (["--steps", "0"], "--steps"),
    (["-H", "0"], "-H"), (["--config", "/nonexistent/darc.toml"], "--config"), (["--eta", "nan"], "--eta"),
])
def test_darc_up_bad_input_exits_nonzero_with_one_line(argv, flag):
    r = darc("up", *argv)
    assert r.returncode != 0
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and flag in lines[0] and "Traceback" not in r.stderr, r.stderr


@pytest.mark.parametrize("argv", [["bridge", "--help"], ["train", "--help"], ["dataset", "--help"],
                                  ["train", "cvae", "--help"], ["train", "lstm", "--help"], ["certs", "--help"],
                                  ["worker", "--help"], ["router", "--help"], ["up", "--help"], ["bench", "loop", "--help"]])
def test_every_subcommand_has_help(argv):
    r = darc(*argv)
    assert r.returncode == 0 and r.stdout.startswith(f"usage: darc {' '.join(a for a in argv if a != '--help')}"), r.stderr


def test_service_flags_override_its_file(tmp_path):
    """A hand-started service reads the same file as darc up, and only typed flags override it."""
    from services.planner.service import PlannerServiceConfig, add_args
    from services.runtime.config import config_from_args, service_parser

    f = toml(tmp_path, '[planner]\nmethod = "NPO-HU"\nH = 4\n')
    p = service_parser("darc planner", "")
    add_args(p)
    cfg = config_from_args(PlannerServiceConfig, p.parse_args(["--config", f, "-H", "6"]), "planner", p)
    assert (cfg.method, cfg.H, cfg.seed) == ("NPO-HU", 6, 0)
    with pytest.raises(ConfigError, match="--horizon: expected an integer >= 1"):
        config_from_args(PlannerServiceConfig, p.parse_args(["--config", f, "-H", "0"]), "planner", p)


def test_darc_up_config_file_runs_what_it_says(tmp_path):
    """darc up --config F with [planner] method = "NPO-HU" gives darc run --method NPO-HU's cost."""
    import json

    from services.inprocess import EpisodeConfig, run_episode
    from services.launcher import free_base_port
    from services.planner.core import PlannerConfig

    f = toml(tmp_path, '[episode]\nsteps = 60\nseed = 2\n[planner]\nmethod = "NPO-HU"\n[simulator]\nplant = "kinematic"\n')
    r = darc("up", "--config", f, "--json", "--base-port", str(free_base_port()), timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    ref = run_episode(EpisodeConfig(scenario="A", steps=60, seed=2, planner=PlannerConfig(method="NPO-HU")))
    assert out["method"] == "NPO-HU" and out["steps"] == 60
    assert out["total_cost"] == pytest.approx(ref.total_cost, rel=1e-9)
